"""The driver page shows the ACC summary over trusted windows only: median with its 95 % interval, quartiles,
and the flagged windows by reason (issue 10, point 5)."""

from __future__ import annotations

import re
from datetime import UTC, datetime

from app.db import unit_of_work
from app.models import AccCalibration
from tests.api.report_helpers import M, add_trip
from tests.signin import BROWSER_ACCEPT, give_password, sign_in


def test_driver_page_summarises_trusted_windows_and_lists_the_flagged(
    client, session_factory, tenant
) -> None:
    trip = add_trip(
        session_factory,
        tenant,
        vehicle_id=tenant.vehicle_id,
        driver_id=tenant.driver_id,
        started_at=datetime(2026, 3, 2, 8, tzinfo=UTC),
        minutes=[M("green", 0.1, 0.1)] * 9,
    )
    # (T, s0, flag); None: refused
    windows = [(1.0, 2.0, None), (1.2, 3.0, None), (1.4, 3.0, None), (1.6, 4.0, None), (2.0, 4.0, None)]
    windows += [(3.0, 5.0, None), (-0.02, 30.0, "not physical: implied time gap -0.02 s ≤ 0"), None]
    windows += [(1.1, 3.0, "oscillating law: damping ratio 0.12 < 0.3")]
    with unit_of_work(session_factory) as session:
        for i, w in enumerate(windows):
            session.add(
                AccCalibration(
                    trip_id=trip,
                    minute_index=i,
                    window_start_s=60.0 * i,
                    window_s=60.0,
                    beta=None if w is None else [0.0, 0.1, -0.1, -0.001],
                    time_gap_s=None if w is None else w[0],
                    standstill_gap_m=None if w is None else w[1],
                    refused="too little excitation" if w is None else None,
                    flag=None if w is None else w[2],
                )
            )
    give_password(session_factory, "manager@alpha-fleet.test")
    assert sign_in(client, "manager@alpha-fleet.test").status_code == 303
    r = client.get(f"/drivers/{tenant.driver_id}", headers={"Accept": BROWSER_ACCEPT})
    assert r.status_code == 200
    summary = re.search(r'<dl class="acc-summary" id="acc-summary">(.*?)</dl>', r.text, re.DOTALL).group(1)
    text = " ".join(re.sub(r"<[^>]+>", " ", summary).split())
    # T of the six trusted windows: 1.0 1.2 1.4 1.6 2.0 3.0 → median 1.5, 95 % interval [x₍₁₎, x₍₆₎]
    assert "median 1.50 s (95 % interval 1.00–3.00 s)" in text
    assert "6 trusted, 2 flagged, 1 not calibrated" in text
    assert "1 &times; not physical (e.g. not physical: implied time gap -0.02 s ≤ 0)" in text
    assert "1 &times; oscillating law" in text
    assert "2 flagged minutes are left out" in r.text
