"""PEMS validations through the real app and database: upload, idempotency, refusals, bad files, the vehicle's
pooled verdict, blob lifetime (gc-blobs) and tenancy.

The PEMS records are made from the *stored* canonical trace of an uploaded trip with app/engine/synth/pems.py,
with a known clock offset (37 s), exhaust delay (2 s) and fuel bias (the PEMS sees 3 % more fuel than the OBD).
"""

from __future__ import annotations

import hashlib
import io
import os
import time
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose
from sqlalchemy import delete, func, select

from app.blobstore import BlobStore
from app.engine.pems import pems_verdict, validate_pems
from app.engine.synth.pems import make_pems_record
from app.engine.synth.traffic import make_trip
from app.ingest.pems import read_pems
from app.models import PemsValidation
from app.services import trips
from app.services.pems import engine_validation
from tests.api.helpers import canonical_csv

LAG_S, DELAY_S, BIAS = 37.0, 2.0, 0.03
HOUR_S = 3600.0


def _trip_csv(seed: int, duration_s: float = 1200.0) -> bytes:
    trace, _ = make_trip("urban", duration_s, rng=np.random.default_rng(seed))
    buffer = io.StringIO()
    trace.to_csv(buffer, index_label="t_s", float_format="%.6g")
    return buffer.getvalue().encode()


def _pems_csv(record: pd.DataFrame) -> bytes:
    """A PEMS export as such tools write it: names on line 1, units on line 2, ';'-separated."""
    lines = ["Time;GPS speed;CO2;CO", "s;km/h;g/s;mg/s"]
    lines += [
        f"{t:.1f};{r.gps_speed_mps * 3.6:.4f};{r.co2_gps:.6f};{r.co_gps * 1000:.5f}"
        for t, r in record.iterrows()
    ]
    return ("\n".join(lines) + "\n").encode()


@pytest.fixture(scope="module")
def trip_files() -> dict[str, bytes]:
    return {"a": _trip_csv(3), "b": _trip_csv(11), "c": _trip_csv(5)}


@dataclass(frozen=True)
class Uploaded:
    trip_id: int
    trace: pd.DataFrame  # the stored canonical trace
    pems: bytes  # a PEMS export of this trip


def _upload_trip(client, tenant, settings, data: bytes, *, seed: int, who: str = "vehicle") -> Uploaded:
    r = client.post("/api/v1/trips", files={"file": ("trip.csv", data)}, headers=tenant.auth(who))
    assert r.status_code == 202, r.text
    trip_id = r.json()["id"]
    trace = pd.read_parquet(settings.trace_dir / f"{trip_id}.parquet")
    record = make_pems_record(trace, lag_s=LAG_S, delay_s=DELAY_S, bias=BIAS, rng=np.random.default_rng(seed))
    return Uploaded(trip_id, trace, _pems_csv(record))


def _post_pems(client, tenant, trip_id: int, data: bytes, who: str = "manager", **fields):
    return client.post(
        f"/api/v1/trips/{trip_id}/pems",
        files={"file": ("pems.csv", data)},
        data={k: str(v) for k, v in fields.items()},
        headers=tenant.auth(who),
    )


def _engine(trace: pd.DataFrame, pems: bytes, **kw):
    return validate_pems(trace, read_pems(pems, "pems.csv").data, **kw)


def _rows(session_factory) -> list[PemsValidation]:
    with session_factory() as session:
        return list(session.scalars(select(PemsValidation).order_by(PemsValidation.id)))


def _blobs(settings) -> set[str]:
    return {p.parent.name + p.name for p in BlobStore(settings.blob_dir).files()}


def test_upload_stores_the_engine_result_and_recovers_the_truth(
    client, tenant, settings, session_factory, trip_files
) -> None:
    up = _upload_trip(client, tenant, settings, trip_files["a"], seed=1)
    r = _post_pems(client, tenant, up.trip_id, up.pems)
    assert r.status_code == 201, r.text
    body = r.json()
    assert r.headers["location"] == f"/api/v1/pems/{body['id']}"
    assert (body["trip_id"], body["vehicle_id"]) == (up.trip_id, tenant.vehicle_id)

    # the same as the engine on the same inputs (the vehicle's profile is diesel_mpv: diesel, 824.2 g/l)
    expected = _engine(up.trace, up.pems, fuel="diesel")
    assert expected.refused is None
    for name in ("lag_s", "correlation", "fuel_lag_s", "fuel_correlation"):
        assert_allclose(body[name], getattr(expected.alignment, name), rtol=1e-12, err_msg=name)
    for name in ("obd_l", "pems_l", "fc_diff", "bias", "common_s"):
        assert_allclose(body[name], getattr(expected, name), rtol=1e-12, err_msg=name)
    assert (body["fuel_type"], body["fuel_density_g_per_l"]) == ("diesel", 824.2)
    assert body["refused"] is None and body["centre_s"] == 0.0
    assert [s["slot_s"] for s in body["slots"]] == [30.0, 60.0, 120.0, 180.0, 300.0, 600.0]
    for got, want in zip(body["slots"], expected.slots, strict=True):
        assert got["n"] == want.n == len(got["errors"])
        assert_allclose(got["errors"], want.errors, rtol=1e-12)
        assert_allclose(got["obd_l"], want.obd_l, rtol=1e-12)
        assert_allclose(got["pems_l"], want.pems_l, rtol=1e-12)
        assert_allclose(got["p90_err"], want.p90_err, rtol=1e-12)
    assert [b["n"] for b in body["rpm_bands"]] == [b.n for b in expected.rpm_bands]
    assert sum(b["n"] for b in body["rpm_bands"]) == body["slots"][3]["n"]  # the 3-min slots, by median RPM
    assert body["verdict"]["slot_s"] == expected.verdict.slot_s
    assert body["verdict"]["message"] == expected.verdict.message

    # the truth: lag within one sample (1 Hz), bias within 1 %
    assert abs(body["lag_s"] - LAG_S) <= 1.0
    assert abs(body["pems_l"] / body["obd_l"] - (1 + BIAS)) < 0.01
    assert abs(body["fuel_lag_s"] - DELAY_S) <= 1.0

    # stored: the row's columns, the export byte for byte in the blob store
    sha = hashlib.sha256(up.pems).hexdigest()
    assert body["pems"]["sha256"] == sha and body["pems"]["size_bytes"] == len(up.pems)
    assert body["pems"]["filename"] == "pems.csv" and body["pems"]["sample_step_s"] == 1.0
    assert BlobStore(settings.blob_dir).read(sha) == up.pems
    [row] = _rows(session_factory)
    assert (row.trip_id, row.pems_sha256, row.pems_filename, row.fuel_type) == (
        up.trip_id,
        sha,
        "pems.csv",
        "diesel",
    )
    assert row.verdict == expected.verdict.message
    assert row.results["lag_s"] == body["lag_s"]

    assert client.get(r.headers["location"], headers=tenant.auth("viewer")).json() == body
    listed = client.get(f"/api/v1/trips/{up.trip_id}/pems", headers=tenant.auth("viewer")).json()
    assert listed == {"items": [body], "total": 1}


def test_same_bytes_again_is_the_same_validation(
    client, tenant, settings, session_factory, trip_files
) -> None:
    up = _upload_trip(client, tenant, settings, trip_files["a"], seed=1)
    first = _post_pems(client, tenant, up.trip_id, up.pems)
    again = client.post(
        f"/api/v1/trips/{up.trip_id}/pems?filename=again.csv", content=up.pems, headers=tenant.auth("admin")
    )
    assert (first.status_code, again.status_code) == (201, 200)
    assert again.json() == first.json()
    assert again.headers["location"] == first.headers["location"]
    assert len(_rows(session_factory)) == 1
    assert len(_blobs(settings)) == 2  # the trip's upload and the PEMS export

    # another fuel is another validation of the same bytes (eq. 35 with petrol's carbon fraction and density)
    petrol = _post_pems(client, tenant, up.trip_id, up.pems, fuel="petrol")
    assert petrol.status_code == 201
    p = petrol.json()
    assert (p["fuel_type"], p["fuel_density_g_per_l"]) == ("petrol", 745.0)
    assert_allclose(p["pems_l"], _engine(up.trace, up.pems, fuel="petrol").pems_l, rtol=1e-12)
    dense = _post_pems(client, tenant, up.trip_id, up.pems, fuel="diesel", density=840)
    assert dense.status_code == 201 and dense.json()["fuel_density_g_per_l"] == 840.0
    # litres scale with 1/density at one carbon mass
    assert_allclose(dense.json()["pems_l"], first.json()["pems_l"] * 824.2 / 840.0, rtol=1e-9)
    assert [r.fuel_type for r in _rows(session_factory)] == ["diesel", "petrol", "diesel"]
    assert len(_blobs(settings)) == 2
    items = client.get(f"/api/v1/trips/{up.trip_id}/pems", headers=tenant.auth("viewer")).json()["items"]
    assert [i["id"] for i in items] == [dense.json()["id"], p["id"], first.json()["id"]]  # newest first


def test_another_trips_pems_is_a_stored_refusal(
    client, tenant, settings, session_factory, trip_files
) -> None:
    a = _upload_trip(client, tenant, settings, trip_files["a"], seed=1)
    b = _upload_trip(client, tenant, settings, trip_files["b"], seed=2)
    r = _post_pems(client, tenant, b.trip_id, a.pems)
    assert r.status_code == 201, r.text
    body = r.json()
    expected = _engine(b.trace, a.pems, fuel="diesel")
    assert body["refused"] == expected.refused and "not of this trip" in body["refused"]
    assert body["message"].startswith("refused: ")
    assert body["correlation"] < 0.9
    assert_allclose(body["correlation"], expected.alignment.correlation, rtol=1e-12)
    assert (body["obd_l"], body["pems_l"], body["fc_diff"], body["verdict"]) == (None, None, None, None)
    assert body["slots"] == [] and body["rpm_bands"] == []
    [row] = _rows(session_factory)
    assert row.trip_id == b.trip_id and row.results["refused"] == expected.refused
    assert row.verdict == body["message"]
    assert hashlib.sha256(a.pems).hexdigest() in _blobs(settings)


def test_broken_pems_file_is_422_and_leaves_nothing(
    client, tenant, settings, session_factory, trip_files
) -> None:
    up = _upload_trip(client, tenant, settings, trip_files["a"], seed=1)
    before = _blobs(settings)
    lines = up.pems.decode().splitlines()
    t, _speed, *rest = lines[5].split(";")
    lines[5] = ";".join([t, "-40.0", *rest])  # line 6 of the file: a negative GPS speed
    r = _post_pems(client, tenant, up.trip_id, ("\n".join(lines) + "\n").encode())
    assert r.status_code == 422
    assert r.headers["content-type"] == "application/problem+json"
    problem = r.json()
    assert problem["code"] == "negative-speed"
    assert problem["location"] == "pems.csv line 5"  # line 5 once the units row is merged into the header
    assert problem["filename"] == "pems.csv"
    no_co2 = _post_pems(client, tenant, up.trip_id, b"t_s,gps_speed_kmh\n0,10\n1,11\n2,12\n")
    assert no_co2.status_code == 422 and no_co2.json()["code"] == "no-co2"
    bad_fuel = _post_pems(client, tenant, up.trip_id, up.pems, fuel="kerosene")
    assert bad_fuel.status_code == 422 and bad_fuel.json()["field"] == "fuel"
    bad_density = _post_pems(client, tenant, up.trip_id, up.pems, density="heavy")
    assert bad_density.status_code == 422 and bad_density.json()["field"] == "density"
    assert _rows(session_factory) == []
    assert _blobs(settings) == before


def test_trip_without_fuel_rate_is_409(client, tenant, settings, session_factory, trip_files) -> None:
    r = client.post(
        "/api/v1/trips", files={"file": ("t.csv", canonical_csv())}, headers=tenant.auth("vehicle")
    )
    up = _upload_trip(client, tenant, settings, trip_files["a"], seed=1)
    answer = _post_pems(client, tenant, r.json()["id"], up.pems)
    assert answer.status_code == 409 and answer.json()["code"] == "no-fuel-rate"
    assert _rows(session_factory) == []


def test_vehicle_verdict_pools_its_trips(client, tenant, settings, session_factory, trip_files) -> None:
    a = _upload_trip(client, tenant, settings, trip_files["a"], seed=1)
    c = _upload_trip(client, tenant, settings, trip_files["c"], seed=4)
    b = _upload_trip(client, tenant, settings, trip_files["b"], seed=2)
    ids = {}
    for up in (a, c):
        r = _post_pems(client, tenant, up.trip_id, up.pems)
        assert r.status_code == 201 and r.json()["refused"] is None
        ids[up.trip_id] = r.json()["id"]
    refused = _post_pems(client, tenant, b.trip_id, a.pems)
    assert refused.json()["refused"]
    # a refused upload for trip a does not take its accepted validation out of the pool
    assert _post_pems(client, tenant, a.trip_id, b.pems).json()["refused"]

    r = client.get(f"/api/v1/vehicles/{tenant.vehicle_id}/pems", headers=tenant.auth("viewer"))
    assert r.status_code == 200, r.text
    body = r.json()
    runs = [_engine(a.trace, a.pems, fuel="diesel"), _engine(c.trace, c.pems, fuel="diesel")]
    from_engine = pems_verdict(runs)
    from_rows = pems_verdict([engine_validation(v.results) for v in _rows(session_factory)])
    assert from_rows.n_trips == from_engine.n_trips == body["verdict"]["n_trips"] == 2
    for want in (from_engine, from_rows):
        assert body["verdict"]["slot_s"] == want.slot_s
        assert body["verdict"]["n_slots"] == {f"{k:g}": v for k, v in want.n_slots.items()}
        assert body["verdict"]["message"] == want.message
        assert_allclose(
            [body["verdict"]["quantiles"][f"{k:g}"] for k in want.quantiles],
            list(want.quantiles.values()),
            rtol=1e-12,
        )
    assert body["verdict"]["n_slots"]["30"] == sum(run.slots[0].n for run in runs)
    assert [(t["trip_id"], t["validation_id"]) for t in body["trips"]] == sorted(ids.items())
    assert_allclose([t["obd_l"] for t in body["trips"]], [run.obd_l for run in runs], rtol=1e-12)
    assert_allclose([t["pems_l"] for t in body["trips"]], [run.pems_l for run in runs], rtol=1e-12)
    assert_allclose(body["obd_l"], sum(run.obd_l for run in runs), rtol=1e-12)
    assert_allclose(body["pems_l"], sum(run.pems_l for run in runs), rtol=1e-12)
    assert_allclose(body["fc_diff"], abs(body["obd_l"] - body["pems_l"]) / body["pems_l"], rtol=1e-12)
    assert body["refused"] == [
        {"trip_id": b.trip_id, "validation_id": refused.json()["id"], "refused": refused.json()["refused"]}
    ]
    empty = client.get(
        f"/api/v1/vehicles/{tenant.other_vehicle_id}/pems", headers=tenant.auth("viewer")
    ).json()
    assert (empty["trips"], empty["refused"], empty["verdict"]["slot_s"], empty["verdict"]["n_trips"]) == (
        [],
        [],
        None,
        0,
    )


def _age_blobs(settings, age_s: float) -> None:
    then = time.time() - age_s
    for path in BlobStore(settings.blob_dir).files():
        os.utime(path, (then, then))


def _orphans(session_factory, settings) -> list[tuple[str, str]]:
    storage = trips.Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    with session_factory() as session:
        found = trips.find_orphan_files(session, storage, HOUR_S)
    return [(f.kind, f.path.parent.name + f.path.name) for f in found.files]


def test_gc_blobs_keeps_a_referenced_pems_blob(client, tenant, settings, session_factory, trip_files) -> None:
    up = _upload_trip(client, tenant, settings, trip_files["a"], seed=1)
    assert _post_pems(client, tenant, up.trip_id, up.pems).status_code == 201
    sha = hashlib.sha256(up.pems).hexdigest()
    _age_blobs(settings, 2 * HOUR_S)
    assert _orphans(session_factory, settings) == []
    # the row goes without its file (a crash between the commit and the file removal): now an orphan
    with session_factory() as session, session.begin():
        session.execute(delete(PemsValidation))
    assert _orphans(session_factory, settings) == [("blob", sha)]
    assert BlobStore(settings.blob_dir).exists(sha)  # listing only


def test_delete_removes_the_validation_and_its_unshared_blob(
    client, tenant, settings, session_factory, trip_files
) -> None:
    a = _upload_trip(client, tenant, settings, trip_files["a"], seed=1)
    c = _upload_trip(client, tenant, settings, trip_files["c"], seed=4)
    sha = hashlib.sha256(a.pems).hexdigest()
    first = _post_pems(client, tenant, a.trip_id, a.pems).json()
    shared = _post_pems(client, tenant, c.trip_id, a.pems).json()  # the same bytes on another trip (refused)
    assert shared["pems"]["sha256"] == sha
    assert client.delete(f"/api/v1/pems/{first['id']}", headers=tenant.auth("manager")).status_code == 403
    assert client.delete(f"/api/v1/pems/{first['id']}", headers=tenant.auth("admin")).status_code == 204
    assert client.get(f"/api/v1/pems/{first['id']}", headers=tenant.auth("admin")).status_code == 404
    assert client.delete(f"/api/v1/pems/{first['id']}", headers=tenant.auth("admin")).status_code == 404
    assert sha in _blobs(settings)  # still the other validation's
    assert client.delete(f"/api/v1/pems/{shared['id']}", headers=tenant.auth("admin")).status_code == 204
    assert sha not in _blobs(settings)
    assert _rows(session_factory) == []

    # deleting a trip takes its validations and their exports with it
    again = _post_pems(client, tenant, a.trip_id, a.pems).json()
    assert again["pems"]["sha256"] in _blobs(settings)
    assert client.delete(f"/api/v1/trips/{a.trip_id}", headers=tenant.auth("admin")).status_code == 204
    assert _rows(session_factory) == [] and sha not in _blobs(settings)


def test_tenancy_and_roles(client, tenant, other_tenant, settings, session_factory, trip_files) -> None:
    up = _upload_trip(client, tenant, settings, trip_files["a"], seed=1)
    for who in ("vehicle", "driver", "viewer"):
        r = _post_pems(client, tenant, up.trip_id, up.pems, who=who)
        assert r.status_code == 403, who
    assert _rows(session_factory) == []
    made = _post_pems(client, tenant, up.trip_id, up.pems, who="admin").json()

    # another fleet: every id answers 404, as a missing one would
    for method, url in (
        ("post", f"/api/v1/trips/{up.trip_id}/pems"),
        ("get", f"/api/v1/trips/{up.trip_id}/pems"),
        ("get", f"/api/v1/pems/{made['id']}"),
        ("delete", f"/api/v1/pems/{made['id']}"),
        ("get", f"/api/v1/vehicles/{tenant.vehicle_id}/pems"),
    ):
        kw = {"files": {"file": ("pems.csv", up.pems)}} if method == "post" else {}
        r = getattr(client, method)(url, headers=other_tenant.auth("admin"), **kw)
        assert r.status_code == 404, (method, url)
        assert r.headers["content-type"] == "application/problem+json"
    assert client.get("/api/v1/pems/999999", headers=tenant.auth("admin")).status_code == 404

    # the trip's own vehicle reads it; the other vehicle and a driver user (not their trip) do not
    assert client.get(f"/api/v1/pems/{made['id']}", headers=tenant.auth("vehicle")).status_code == 200
    assert client.get(f"/api/v1/pems/{made['id']}", headers=tenant.auth("other_vehicle")).status_code == 404
    assert client.get(f"/api/v1/pems/{made['id']}", headers=tenant.auth("driver")).status_code == 404
    own = client.get(f"/api/v1/vehicles/{tenant.vehicle_id}/pems", headers=tenant.auth("vehicle")).json()
    assert [t["trip_id"] for t in own["trips"]] == [up.trip_id]
    mine = client.get(f"/api/v1/vehicles/{tenant.vehicle_id}/pems", headers=tenant.auth("driver")).json()
    assert mine["trips"] == [] and mine["verdict"]["n_trips"] == 0  # a driver's view: their own trips only
    assert client.get("/api/v1/trips/1/pems").status_code == 401
    with session_factory() as session:
        assert session.scalar(select(func.count()).select_from(PemsValidation)) == 1
