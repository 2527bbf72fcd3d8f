"""The admin CLI against a real migrated SQLite database: JSON output, errors, tokens that work."""

from __future__ import annotations

import io
import json
import os
import socket

import pytest
from sqlalchemy import select

from app.cli import main
from app.config import get_settings
from app.db import make_engine, make_session_factory
from app.models import ApiToken, Fleet, MinuteScore, Trip, User, Vehicle
from app.services import sessions
from app.services.auth import authenticate_token
from app.services.security import verify_password
from tests.api.helpers import canonical_csv
from tests.conftest import add_bare_trip
from tests.samples import SAMPLES


def run(capsys, *argv: str, stdin: str | None = None, monkeypatch=None) -> tuple[int, dict]:
    if stdin is not None:
        monkeypatch.setattr("sys.stdin", io.StringIO(stdin))
    code = main(list(argv))
    out = capsys.readouterr().out.strip().splitlines()
    return code, json.loads(out[-1]) if out else {}


def _session():
    return make_session_factory(make_engine(get_settings().sqlalchemy_url))()


def test_admin_commands(cli_env, capsys, monkeypatch) -> None:
    code, out = run(capsys, "migrate", "--json")
    assert code == 0 and out["revision"] == "head" and out["database"].endswith("var/ecoleaf.db")
    assert (cli_env / "var" / "ecoleaf.db").exists()

    code, fleet = run(capsys, "fleet", "create", "Acme Logistics", "--json")
    assert code == 0 and fleet == {"id": 1, "name": "Acme Logistics"}
    code, problem = run(capsys, "fleet", "create", "Acme Logistics", "--json")
    assert code == 1 and problem["status"] == 409 and problem["code"] == "fleet-exists"

    code, vehicle = run(
        capsys,
        "vehicle",
        "create",
        "--fleet",
        "Acme Logistics",
        "--name",
        "Van 7",
        "--profile",
        "petrol_compact",
        "--json",
    )
    assert code == 0 and vehicle == {
        "id": 1,
        "fleet_id": 1,
        "name": "Van 7",
        "profile": "petrol_compact",
        "vehicle_class": "petrol_compact",
    }
    code, problem = run(capsys, "vehicle", "create", "--fleet", "Nope", "--name", "X", "--json")
    assert code == 1 and problem["status"] == 404

    code, driver = run(capsys, "driver", "create", "--fleet", "Acme Logistics", "--name", "Ann", "--json")
    assert code == 0 and driver == {"id": 1, "fleet_id": 1, "name": "Ann"}

    code, user = run(
        capsys,
        "user",
        "create",
        "--fleet",
        "Acme Logistics",
        "--email",
        "Boss@Acme.io",
        "--role",
        "admin",
        "--password-stdin",
        "--json",
        stdin="correct horse battery\n",
        monkeypatch=monkeypatch,
    )
    assert code == 0 and user["email"] == "boss@acme.io" and user["role"] == "admin"
    code, problem = run(
        capsys,
        "user",
        "create",
        "--fleet",
        "Acme Logistics",
        "--email",
        "d@acme.io",
        "--role",
        "driver",
        "--json",
    )
    assert code == 1 and problem["code"] == "invalid-driver"
    code, du = run(
        capsys,
        "user",
        "create",
        "--fleet",
        "Acme Logistics",
        "--email",
        "d@acme.io",
        "--role",
        "driver",
        "--driver-id",
        "1",
        "--json",
    )
    assert code == 0 and du["driver_id"] == 1
    with _session() as session:
        stored = session.scalars(select(User).where(User.email == "boss@acme.io")).one()
        assert stored.password_hash.startswith("$argon2id$v=19$m=65536,t=3,p=4$")
        assert verify_password("correct horse battery", stored.password_hash)
        assert not verify_password("wrong", stored.password_hash)

    code, vt = run(capsys, "token", "create", "--vehicle", "1", "--json")
    assert code == 0 and list(vt) == ["token"] and vt["token"].startswith("ecl_")
    code, ut = run(capsys, "token", "create", "--user", "boss@acme.io", "--json")
    assert code == 0
    code, problem = run(capsys, "token", "create", "--vehicle", "99", "--json")
    assert code == 1 and problem["status"] == 404
    with _session() as session:
        vehicle_principal = authenticate_token(session, vt["token"])
        user_principal = authenticate_token(session, ut["token"])
        assert (vehicle_principal.kind, vehicle_principal.vehicle_id, vehicle_principal.fleet_id) == (
            "vehicle",
            1,
            1,
        )
        assert (user_principal.kind, user_principal.role) == ("user", "admin")
        hashes = session.scalars(select(ApiToken.token_hash)).all()
        assert vt["token"] not in hashes and ut["token"] not in hashes  # only hashes are stored

    code, revoked = run(capsys, "token", "revoke", "--user", "boss@acme.io", "--json")
    assert code == 0 and revoked == {"revoked": 1}
    with _session() as session:
        assert authenticate_token(session, ut["token"]) is None
        still = authenticate_token(session, vt["token"])  # revoking the user's tokens left the vehicle's
        assert (still.kind, still.vehicle_id) == ("vehicle", 1)

    policy = sessions.SessionPolicy.from_settings(get_settings())
    with _session() as session:
        browser = sessions.sign_in(session, "boss@acme.io", "correct horse battery", policy)
        session.commit()
    code, signed_out = run(capsys, "session", "revoke", "--user", "boss@acme.io", "--json")
    assert code == 0 and signed_out == {"revoked": 1}
    with _session() as session:
        assert sessions.authenticate_session(session, browser.cookie, policy) is None
    code, problem = run(capsys, "session", "revoke", "--user", "nobody@acme.io", "--json")
    assert code == 1 and problem["code"] == "user-not-found"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_rescore_queues_every_stored_trip_once(cli_env, capsys) -> None:
    """`ecoleaf rescore` (after an upgrade) queues a score_trip job per scored or failed trip, of one fleet or all;
    a trip already queued is not queued twice; an unknown fleet is a problem."""
    from app.models import Job

    assert main(["migrate"]) == 0
    with _session() as session:
        trip = add_bare_trip(session)  # fleet "F"
        trip.status = "scored"
        other = Fleet(name="Other")
        session.add(other)
        session.flush()
        car = Vehicle(fleet_id=other.id, name="W", profile="diesel_mpv", vehicle_class="diesel_mpv")
        session.add(car)
        session.flush()
        failed, queued_already = (
            Trip(
                fleet_id=other.id,
                vehicle_id=car.id,
                source_format="csv",
                filename=f"{status}.csv",
                blob_sha256=str(k) * 64,
                size_bytes=1,
                duration_s=60.0,
                status=status,
            )
            for k, status in enumerate(("failed", "queued"), start=1)
        )
        session.add_all([failed, queued_already])
        session.commit()
        ids = {"F": trip.id, "failed": failed.id}
    code, one = run(capsys, "rescore", "--fleet", "F", "--json")
    assert code == 0 and one == {"queued": {"F": 1}, "trips": 1}
    code, every = run(capsys, "rescore", "--json")
    assert code == 0 and every == {"queued": {"F": 0, "Other": 1}, "trips": 1}  # F's is queued already
    with _session() as session:
        jobs = session.scalars(select(Job).where(Job.kind == "score_trip")).all()
        assert sorted(j.trip_id for j in jobs) == sorted(ids.values())
        assert {j.status for j in jobs} == {"queued"}
    code, problem = run(capsys, "rescore", "--fleet", "Nobody", "--json")
    assert code == 1 and problem["code"] == "fleet-not-found"


@pytest.mark.slow
def test_demo_uploads_through_the_api_and_is_idempotent(cli_env, capsys, monkeypatch) -> None:
    data = cli_env / "samples"
    (data / "carscanner-volvo-v40").mkdir(parents=True)
    (data / "carscanner-volvo-v40" / "drive.csv").write_bytes(canonical_csv())
    (data / "obd-can-capture").mkdir()
    (data / "obd-can-capture" / "bad.log").write_bytes(b"(1600000000.000000) can0 123#01\n")
    dbc = SAMPLES / "obd-can-capture" / "canedge_gnss_imu.dbc"
    (data / "obd-can-capture" / dbc.name).write_bytes(dbc.read_bytes())
    monkeypatch.setenv("ECOLEAF_DEMO_DATA", str(data))
    argv = ("demo", "--no-serve", "--no-synthetic", "--json")

    code, first = run(capsys, *argv, "--port", str(_free_port()))
    assert code == 1  # a rejected demo file is reported, not hidden
    assert [(u["file"], u["status_code"]) for u in first["uploads"]] == [("bad.log", 422), ("drive.csv", 202)]
    assert first["uploads"][0]["code"] == "no-obd-responses"
    # the petrol vehicle's CAN logs are read with the logger's DBC, saved before the uploads
    assert first["dbcs"] == [
        {
            "vehicle_id": first["dbcs"][0]["vehicle_id"],
            "filename": "canedge_gnss_imu.dbc",
            "columns": ["altitude_m", "gps_speed_mps", "grade_rad", "lat_deg", "lon_deg"],
        }
    ]
    # no worker scored the drive (ECOLEAF_WORKERS=0): neither real car has a trip to calibrate from
    assert [(c["job"], c["calibration"]) for c in first["calibrations"]] == [(None, None), (None, None)]
    code, second = run(capsys, *argv, "--port", str(_free_port()))
    assert [u["status_code"] for u in second["uploads"]] == [422, 200]
    assert second["uploads"][1]["id"] == first["uploads"][1]["id"]
    assert second["url"].startswith("http://127.0.0.1:")
    with _session() as session:
        assert len(session.scalars(select(Trip)).all()) == 1
        admin = session.scalars(select(User).where(User.email == "admin@demo.ecoleaf")).one()
        assert verify_password(second["login"]["password"], admin.password_hash)
        assert not verify_password(first["login"]["password"], admin.password_hash)
        assert second["login"]["url"] == second["url"] + "/login"
        policy = sessions.SessionPolicy.from_settings(get_settings())
        signed_in = sessions.sign_in(session, "admin@demo.ecoleaf", second["login"]["password"], policy)
        assert signed_in is not None and signed_in.login.principal.role == "admin"
        assert authenticate_token(session, first["admin_token"]) is None  # rotated
        assert authenticate_token(session, second["admin_token"]).role == "admin"


@pytest.mark.slow
def test_demo_calibrates_each_real_car_from_its_own_logs_and_scores_them_with_it(
    cli_env, capsys, monkeypatch
) -> None:
    data = cli_env / "samples"
    volvo = SAMPLES / "carscanner-volvo-v40" / "2019-03-22 07-20-09.csv"  # the 2-minute drive
    (data / "carscanner-volvo-v40").mkdir(parents=True)
    (data / "carscanner-volvo-v40" / volvo.name).write_bytes(volvo.read_bytes())
    monkeypatch.setenv("ECOLEAF_DEMO_DATA", str(data))
    monkeypatch.setenv("ECOLEAF_WORKERS", "1")
    get_settings.cache_clear()
    argv = ("demo", "--no-serve", "--no-synthetic", "--json")

    code, first = run(capsys, *argv, "--port", str(_free_port()))
    assert code == 0 and first["trips"] == {"scored": 1}, first
    volvo_car, can_car = first["calibrations"]
    # the Volvo's own calibration, made from its one drive: 2 minutes, so provisional, on the diesel profile
    assert volvo_car["job"]["status"] == "done" and volvo_car["job"]["rescore"] is True
    c = volvo_car["calibration"]
    assert (c["version"], c["status"], c["fuel_type"], c["base_profile"]) == (
        1,
        "provisional",
        "diesel",
        "diesel_mpv",
    )
    assert 1.5 < c["n_minutes"] < 2.5
    assert (can_car["job"], can_car["calibration"]) == (None, None)  # no CAN capture in this data
    trip_id = first["uploads"][0]["id"]
    with _session() as session:
        trip = session.get(Trip, trip_id)
        car = session.get(Vehicle, trip.vehicle_id)
        assert (car.id, car.name, car.profile) == (volvo_car["vehicle_id"], "Volvo V40 D2", "diesel_mpv")
        minutes = session.scalars(select(MinuteScore).where(MinuteScore.trip_id == trip_id)).all()
        # re-scored with it: every minute carries the version (the first scoring had none)
        assert minutes and {(m.calibration_version, m.provisional) for m in minutes} == {(1, True)}

    # a re-run keeps the calibration: no second version, no job
    code, second = run(capsys, *argv, "--port", str(_free_port()))
    assert code == 0 and second["calibrations"][0]["job"] is None
    assert second["calibrations"][0]["calibration"]["version"] == 1


@pytest.mark.slow
def test_worker_process_runs_queued_jobs_and_stops_on_sigterm(cli_env, capsys) -> None:
    """`ecoleaf worker` runs a queued job with the registered handler, records its failure, exits on TERM."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from app.db import unit_of_work
    from app.jobs import enqueue
    from app.models import Job

    assert main(["migrate"]) == 0
    factory = make_session_factory(make_engine(get_settings().sqlalchemy_url))
    with unit_of_work(factory) as session:
        trip = add_bare_trip(session, filename="gone.csv", blob_sha256="f" * 64)
        job_id = enqueue(session, "score_trip", trip.id).id  # its trace and blob do not exist
    worker = subprocess.Popen(
        [sys.executable, "-m", "app", "worker", "--threads", "1"],
        env=dict(os.environ),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.monotonic() + 180
        status = "queued"
        while status in ("queued", "running") and time.monotonic() < deadline and worker.poll() is None:
            time.sleep(0.2)
            with factory() as session:
                status = session.get(Job, job_id).status
        # background priority by default: niced by ECOLEAF_WORKER_NICE and under SCHED_IDLE, threads included
        policy = {os.sched_getscheduler(int(t)) for t in os.listdir(f"/proc/{worker.pid}/task")}
        nice = os.getpriority(os.PRIO_PROCESS, worker.pid)
    finally:
        worker.send_signal(signal.SIGTERM)
        output, _ = worker.communicate(timeout=60)
    assert worker.returncode == 0, output
    assert "ecoleaf worker: 1 thread(s)" in output and "at nice +10, SCHED_IDLE" in output
    assert policy == {os.SCHED_IDLE} and nice == min(os.getpriority(os.PRIO_PROCESS, 0) + 10, 19)
    with factory() as session:
        job = session.get(Job, job_id)
        assert (job.status, job.attempts) == ("failed", 1)
        # the registered scoring handler's own refusal, in plain words (a crash of the worker or of a wrong
        # handler, e.g. an ImportError or TypeError, also fails the job but not with this message)
        assert job.error.startswith(f"ScoringError: The trace of trip {trip.id} is no longer stored"), (
            job.error
        )
        failed = session.get(Trip, trip.id)
        assert (failed.status, failed.error) == ("failed", job.error)


@pytest.mark.parametrize(
    ("nice", "sched_idle", "words", "policy"),
    [(0, False, "normal priority", "SCHED_OTHER"), (3, False, "nice +3", "SCHED_OTHER"), (0, True, "SCHED_IDLE", "SCHED_IDLE")],
)  # fmt: skip
def test_a_workers_priority_is_lowered_as_asked(nice, sched_idle, words, policy) -> None:
    """In a process of its own (a priority once lowered stays so): the niceness added, the policy set."""
    import subprocess
    import sys

    code = (
        "import os; from app.cli.admin import lower_worker_priority as lower; "
        f"before = os.nice(0); said = lower({nice}, {sched_idle}); "
        "print(said, os.nice(0) - before, os.sched_getscheduler(0), sep='|')"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    said, added, got = done.stdout.strip().split("|")
    assert said == words and int(added) == nice and int(got) == getattr(os, policy)
