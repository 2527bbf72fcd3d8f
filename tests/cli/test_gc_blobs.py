"""The orphan sweeper: blobs and traces no trip references, past a grace period, listed then deleted.

One scenario on the real stores and a migrated database: two fleets' trips share one blob, a trip row
vanished while its trace stayed (a crash between commit and file removal), a blob written without
its trip (a crash before commit), a temporary file of an interrupted durable write, fresh orphans
inside the grace period and a file that is not the stores'.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from sqlalchemy import delete

from app.blobstore import BlobStore, write_durably
from app.cli import main
from app.config import get_settings
from app.db import make_engine, make_session_factory, unit_of_work
from app.models import Trip
from app.services import tenancy, trips
from tests.api.helpers import canonical_csv

HOUR_S = 3600.0


@dataclass(frozen=True)
class Scene:
    kept: tuple[Path, ...]  # referenced files (all with old mtimes) and a foreign file
    old_orphans: dict[Path, str]  # path -> kind
    fresh_orphans: tuple[Path, ...]


def _age(path: Path, age_s: float) -> None:
    then = time.time() - age_s
    os.utime(path, (then, then))


def build_scene(session_factory, storage: trips.Storage) -> Scene:
    shared, lost = canonical_csv(seed=11), canonical_csv(seed=12)
    with unit_of_work(session_factory) as session:
        fleet_a = tenancy.create_fleet(session, "Fleet A")
        fleet_b = tenancy.create_fleet(session, "Fleet B")
        van_a = tenancy.create_vehicle(session, fleet_a, "van A")
        van_b = tenancy.create_vehicle(session, fleet_b, "van B")
        trip_a = trips.accept_upload(session, storage, vehicle=van_a, data=shared, filename="a.csv").trip
        trip_b = trips.accept_upload(session, storage, vehicle=van_b, data=shared, filename="b.csv").trip
        trip_c = trips.accept_upload(session, storage, vehicle=van_a, data=lost, filename="c.csv").trip
        ids = trip_a.id, trip_b.id, trip_c.id
    shared_blob = storage.blobs.path(hashlib.sha256(shared).hexdigest())
    lost_blob = storage.blobs.path(hashlib.sha256(lost).hexdigest())
    assert shared_blob.is_file() and lost_blob.is_file()
    # trip A's row goes (fleet B still uses the blob), trip C's row goes with the only use of its blob;
    # their files stay behind, as after a crash between the commit and the file removal
    with unit_of_work(session_factory) as session:
        session.execute(delete(Trip).where(Trip.id.in_([ids[0], ids[2]])))

    orphan_blob = storage.blobs.path(storage.blobs.put(b"bytes of an upload whose trip never committed")[0])
    temp = shared_blob.parent / ".tmp-crashed"
    temp.write_bytes(b"half a blob")
    foreign = storage.trace_dir / "README.txt"
    foreign.write_text("not a trace")
    fresh_blob = storage.blobs.path(storage.blobs.put(b"an upload in flight")[0])
    fresh_trace = storage.trace_path(ids[2] + 100)
    write_durably(fresh_trace, lambda fh: fh.write(storage.trace_path(ids[1]).read_bytes()))

    scene = Scene(
        kept=(shared_blob, storage.trace_path(ids[1]), foreign),
        old_orphans={
            storage.trace_path(ids[0]): "trace",
            storage.trace_path(ids[2]): "trace",
            lost_blob: "blob",
            orphan_blob: "blob",
            temp: "temp",
        },
        fresh_orphans=(fresh_blob, fresh_trace),
    )
    for path in (*scene.kept, *scene.old_orphans):
        _age(path, 2 * HOUR_S)
    _age(fresh_blob, 0.5 * HOUR_S)
    return scene


def _expected(scene: Scene) -> list[tuple[Path, int, str]]:
    return sorted(
        ((p, p.stat().st_size, kind) for p, kind in scene.old_orphans.items()), key=lambda t: str(t[0])
    )


@pytest.fixture
def storage(settings) -> trips.Storage:
    return trips.Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)


def test_find_and_delete_orphans(session_factory, storage) -> None:
    scene = build_scene(session_factory, storage)
    expected = _expected(scene)
    with session_factory() as session:
        found = trips.find_orphan_files(session, storage, HOUR_S)
    assert [(f.path, f.size_bytes, f.kind) for f in found.files] == expected
    assert found.size_bytes == sum(size for _, size, _ in expected) > 0
    assert all(p.exists() for p in (*scene.kept, *scene.old_orphans, *scene.fresh_orphans))  # listing only

    trips.delete_orphan_files(storage, found)
    assert not any(p.exists() for p in scene.old_orphans)
    assert all(p.exists() for p in (*scene.kept, *scene.fresh_orphans))
    with session_factory() as session:
        assert trips.find_orphan_files(session, storage, HOUR_S).files == ()
        # an hour later the fresh ones are past the grace period too (the shared blob stays referenced)
        later = trips.find_orphan_files(session, storage, HOUR_S, now=time.time() + HOUR_S)
    assert sorted(f.path for f in later.files) == sorted(scene.fresh_orphans)
    assert {f.kind for f in later.files} == {"blob", "trace"}


def test_empty_stores_and_bad_grace(session_factory, storage) -> None:
    with session_factory() as session:
        assert trips.find_orphan_files(session, storage, 0.0).files == ()
        for bad in (-1.0, float("nan"), float("inf")):
            with pytest.raises(ValueError, match="older_than_s"):
                trips.find_orphan_files(session, storage, bad)


def _gc(capsys, *argv: str) -> tuple[int, str]:
    code = main(["gc-blobs", *argv])
    return code, capsys.readouterr().out


def test_gc_blobs_command(cli_env, capsys) -> None:
    assert main(["migrate", "--json"]) == 0
    capsys.readouterr()
    settings = get_settings()
    engine = make_engine(settings.sqlalchemy_url)
    try:
        storage = trips.Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
        scene = build_scene(make_session_factory(engine), storage)
    finally:
        engine.dispose()
    expected = _expected(scene)
    total = sum(size for _, size, _ in expected)
    as_json = [{"path": str(p), "bytes": size, "kind": kind} for p, size, kind in expected]

    code, out = _gc(capsys, "--json")
    assert code == 0
    assert json.loads(out) == {"orphans": as_json, "deleted": False, "bytes": total}
    assert all(p.exists() for p in scene.old_orphans)

    code, out = _gc(capsys)
    assert code == 0
    lines = out.strip().splitlines()
    assert len(lines) == len(expected) + 1
    assert (
        lines[-1]
        == f"{len(expected)} orphan file(s), {total} bytes, older than 3600 s found (dry run; --delete removes them)"
    )
    assert all(str(p) in line for (p, _, _), line in zip(expected, lines[:-1], strict=True))

    # a grace period longer than the orphans' age: nothing qualifies
    code, out = _gc(capsys, "--older-than-s", str(3 * HOUR_S), "--json")
    assert (code, json.loads(out)) == (0, {"orphans": [], "deleted": False, "bytes": 0})

    code, out = _gc(capsys, "--delete", "--json")
    assert code == 0
    assert json.loads(out) == {"orphans": as_json, "deleted": True, "bytes": total}
    assert not any(p.exists() for p in scene.old_orphans)
    assert all(p.exists() for p in (*scene.kept, *scene.fresh_orphans))

    code, out = _gc(capsys, "--delete")
    assert code == 0
    assert out.strip() == "0 orphan file(s), 0 bytes, older than 3600 s deleted"

    with pytest.raises(SystemExit) as exc:
        main(["gc-blobs", "--older-than-s", "-5"])
    assert exc.value.code == 2
    assert "--older-than-s must be finite and >= 0" in capsys.readouterr().err
