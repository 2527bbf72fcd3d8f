"""The fleet page's ranking of a large fleet: the best and the last :data:`RANKING_ENDS` drivers (those to coach),
the count of those between with a link to all of them; ``?ranking=all`` lists every driver, in the API's order."""

from __future__ import annotations

import re
from datetime import UTC, datetime

from app.db import unit_of_work
from app.frontend.routes_fleet import RANKING_ENDS
from app.models import Driver
from tests.api.report_helpers import M, add_trip
from tests.signin import BROWSER_ACCEPT, give_password, sign_in

HTML = {"Accept": BROWSER_ACCEPT}
ROW = re.compile(r'<tr data-driver-id="(\d+)">')


def test_a_large_fleet_shows_both_ends_of_the_ranking_and_links_to_all(client, session_factory, tenant):
    n = 2 * RANKING_ENDS + 7
    with unit_of_work(session_factory) as session:
        ids = []
        for i in range(n):
            driver = Driver(fleet_id=tenant.fleet_id, name=f"Driver {i:03d}")
            session.add(driver)
            session.flush()
            ids.append(driver.id)
    for i, driver_id in enumerate(ids):  # driver i has i green minutes of n: the ranking is by green share
        add_trip(
            session_factory,
            tenant,
            vehicle_id=tenant.vehicle_id,
            driver_id=driver_id,
            started_at=datetime(2026, 3, 2, 8, tzinfo=UTC),
            minutes=[M("green", 0.1, 0.1)] * (i + 1) + [M("red", 0.3, 0.1)] * (n - i),
        )
    give_password(session_factory, "manager@alpha-fleet.test")
    assert sign_in(client, "manager@alpha-fleet.test").status_code == 303
    api = client.get("/api/v1/fleet/overview", headers=tenant.auth("manager")).json()
    ranked = [d["driver_id"] for d in api["drivers"] if d["driver_id"] in set(ids)]
    assert ranked == ids[::-1]  # the most green first
    names = {d["driver_id"]: d["name"] for d in api["drivers"]}  # read as the fleet's drivers (more than 50)
    assert [names[d] for d in ids] == [f"Driver {i:03d}" for i in range(n)]

    page = client.get("/fleet", headers=HTML)
    assert page.status_code == 200
    shown = [int(x) for x in ROW.findall(page.text)]
    everyone = [d["driver_id"] for d in api["drivers"]]
    assert shown == everyone[:RANKING_ENDS] + everyone[-RANKING_ENDS:]
    hidden = len(everyone) - 2 * RANKING_ENDS
    gap = re.search(
        r'class="ranking-gap"><td colspan="7">… (\d+) drivers ranked (\d+)–(\d+) not shown', page.text
    )
    assert gap and [int(g) for g in gap.groups()] == [hidden, RANKING_ENDS + 1, RANKING_ENDS + hidden]

    link = re.search(r'<a href="([^"]+)">show all (\d+)</a>', page.text)
    assert link and int(link.group(2)) == len(everyone)
    full = client.get(link.group(1).replace("&amp;", "&"), headers=HTML)
    assert [int(x) for x in ROW.findall(full.text)] == everyone and "ranking-gap" not in full.text
