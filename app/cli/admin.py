"""Service administration commands.

``ecoleaf migrate`` · ``ecoleaf serve [--host] [--port]`` · ``ecoleaf worker [--threads N]`` ·
``ecoleaf demo`` · ``ecoleaf fleet create NAME`` · ``ecoleaf vehicle create --fleet NAME --name NAME
[--profile P]`` · ``ecoleaf driver create --fleet NAME --name NAME`` · ``ecoleaf user create --fleet NAME
--email E --role R [--driver-id ID] --password-stdin`` · ``ecoleaf token create (--vehicle ID | --user
EMAIL)`` · ``ecoleaf token revoke (--vehicle ID | --user EMAIL)`` · ``ecoleaf session revoke --user
EMAIL`` · ``ecoleaf gc-blobs [--older-than-s S] [--delete]`` · ``ecoleaf verify-blobs`` (exit 1 when a stored file is
missing or corrupt) · ``ecoleaf rescore [--fleet NAME]`` (after an upgrade: every stored trip scored again). Each
takes ``--json`` and then prints one JSON object on stdout (a problem+json object and exit code 1 on failure).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import Any

from pydantic import ValidationError
from sqlalchemy.engine import make_url

from app.config import get_settings
from app.db import make_engine, make_session_factory, migrate, unit_of_work
from app.errors import AppError, NotFound
from app.models import ROLES, Vehicle
from app.services import tenancy


def _emit(args: argparse.Namespace, payload: dict[str, Any], human: str) -> int:
    print(json.dumps(payload, default=str) if args.json else human)
    return 0


def _fail(args: argparse.Namespace, error: AppError) -> int:
    if args.json:
        print(json.dumps(error.to_problem()))
    else:
        print(f"error: {error.detail}", file=sys.stderr)
    return 1


def _with_session(fn: Callable[[argparse.Namespace, Any], int]) -> Callable[[argparse.Namespace], int]:
    """Run ``fn(args, session)`` in one transaction on the configured database; AppError → exit 1."""

    def run(args: argparse.Namespace) -> int:
        engine = make_engine(get_settings().sqlalchemy_url)
        try:
            with unit_of_work(make_session_factory(engine)) as session:
                return fn(args, session)
        except AppError as error:
            return _fail(args, error)
        finally:
            engine.dispose()

    return run


def _redacted(url: str) -> str:
    return make_url(url).render_as_string(hide_password=True)


def cmd_migrate(args: argparse.Namespace) -> int:
    url = get_settings().sqlalchemy_url
    migrate(url, args.revision)
    return _emit(
        args,
        {"database": _redacted(url), "revision": args.revision},
        f"migrated {_redacted(url)} to {args.revision}",
    )


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    try:
        get_settings()  # refuse to start on bad settings (e.g. the default secret in production)
    except ValidationError as exc:
        print(f"error: invalid settings: {exc.errors()[0]['msg']}", file=sys.stderr)
        return 2
    # SSE streams (live leaves) never finish by themselves: cut them 10 s into a shutdown (clients reconnect)
    uvicorn.run(
        "app.main:create_app",
        factory=True,
        host=args.host,
        port=args.port,
        log_level=args.log_level,
        timeout_graceful_shutdown=10,
    )
    return 0


def lower_worker_priority(nice: int, sched_idle: bool) -> str:
    """Lower this process's CPU priority for background jobs (before any thread or child starts: they inherit
    it): ``nice``, and Linux's SCHED_IDLE policy with ``sched_idle`` where the OS has it. Returns what was done,
    in words (the worker's start-up line)."""
    done = []
    if nice > 0:
        os.nice(nice)
        done.append(f"nice +{nice}")
    if sched_idle:
        if hasattr(os, "SCHED_IDLE"):
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            done.append("SCHED_IDLE")
        else:
            done.append("SCHED_IDLE not available here")
    return ", ".join(done) or "normal priority"


def cmd_worker(args: argparse.Namespace) -> int:
    settings = get_settings()
    nice = settings.worker_nice if args.nice is None else args.nice
    sched_idle = settings.worker_sched_idle if args.sched_idle is None else args.sched_idle
    # before Celery forks its pool (and before any thread starts): the children and threads inherit it
    priority = lower_worker_priority(nice, sched_idle)
    if settings.job_backend == "celery":
        from app.jobs.celery_app import celery_app

        if (
            args.metrics_port
        ):  # the jobs run in the pool's children: their counters reach here through files only
            if not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
                print(
                    "error: --metrics-port with the Celery backend needs PROMETHEUS_MULTIPROC_DIR (the jobs run "
                    "in the pool's child processes; docs/operations.md)",
                    file=sys.stderr,
                )
                return 2
            from app.metrics import serve_worker_metrics

            serve_worker_metrics(args.metrics_port, every_process=True)
        print(f"ecoleaf worker: Celery pool at {priority}", flush=True)
        argv = ["worker", "--loglevel=INFO", f"--concurrency={args.threads or settings.workers or 1}"]
        if celery_app.conf.beat_schedule:  # the scheduled orphan-blob sweep (app/jobs/sweep.py)
            argv += ["--beat", f"--schedule={settings.data_dir / 'celerybeat-schedule'}"]
        celery_app.worker_main(argv)
        return 0
    from app.jobs import LocalExecutor, load_handlers
    from app.metrics import instrument_jobs

    load_handlers()
    instrument_jobs()  # the jobs' run and CPU time, served with --metrics-port
    if args.metrics_port:
        from app.metrics import serve_worker_metrics

        serve_worker_metrics(args.metrics_port)
    engine = make_engine(settings.sqlalchemy_url)
    if settings.gc_freeze:
        from app.config import freeze_start_up_objects

        freeze_start_up_objects()
    # listen: on PostgreSQL a job another process queues starts at once, not at the next poll
    executor = LocalExecutor(
        make_session_factory(engine), args.threads or max(settings.workers, 1), listen=True
    )
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    executor.start()
    url = _redacted(settings.sqlalchemy_url)
    print(f"ecoleaf worker: {executor.workers} thread(s) on {url} at {priority}", flush=True)
    stop.wait()
    executor.shutdown()
    engine.dispose()
    return 0


@_with_session
def cmd_fleet_create(args: argparse.Namespace, session) -> int:
    fleet = tenancy.create_fleet(session, args.name)
    return _emit(args, {"id": fleet.id, "name": fleet.name}, f"fleet {fleet.id} {fleet.name!r} created")


@_with_session
def cmd_vehicle_create(args: argparse.Namespace, session) -> int:
    fleet = tenancy.fleet_by_name(session, args.fleet)
    vehicle = tenancy.create_vehicle(
        session, fleet, args.name, profile=args.profile, vehicle_class=args.vehicle_class
    )
    payload = {
        "id": vehicle.id,
        "fleet_id": fleet.id,
        "name": vehicle.name,
        "profile": vehicle.profile,
        "vehicle_class": vehicle.vehicle_class,
    }
    return _emit(
        args, payload, f"vehicle {vehicle.id} {vehicle.name!r} ({vehicle.profile}) created in {fleet.name!r}"
    )


@_with_session
def cmd_driver_create(args: argparse.Namespace, session) -> int:
    fleet = tenancy.fleet_by_name(session, args.fleet)
    driver = tenancy.create_driver(session, fleet, args.name)
    payload = {"id": driver.id, "fleet_id": fleet.id, "name": driver.name}
    return _emit(args, payload, f"driver {driver.id} {driver.name!r} created in {fleet.name!r}")


@_with_session
def cmd_user_create(args: argparse.Namespace, session) -> int:
    fleet = tenancy.fleet_by_name(session, args.fleet)
    password = None
    if args.password_stdin:
        password = sys.stdin.readline().rstrip("\r\n")
    user = tenancy.create_user(
        session, fleet, args.email, args.role, password=password, driver_id=args.driver_id
    )
    payload = {
        "id": user.id,
        "fleet_id": fleet.id,
        "email": user.email,
        "role": user.role,
        "driver_id": user.driver_id,
    }
    return _emit(args, payload, f"user {user.id} {user.email} ({user.role}) created in {fleet.name!r}")


def _token_owner(args: argparse.Namespace, session) -> dict[str, Any]:
    if args.vehicle is not None:
        vehicle = session.get(Vehicle, args.vehicle)
        if vehicle is None:
            raise NotFound(f"No vehicle with id {args.vehicle}.", code="vehicle-not-found")
        return {"vehicle": vehicle}
    return {"user": tenancy.user_by_email(session, args.user)}


@_with_session
def cmd_token_create(args: argparse.Namespace, session) -> int:
    issued = tenancy.create_token(session, **_token_owner(args, session))
    return _emit(args, {"token": issued.plaintext}, issued.plaintext)


@_with_session
def cmd_token_revoke(args: argparse.Namespace, session) -> int:
    revoked = tenancy.revoke_tokens(session, **_token_owner(args, session))
    return _emit(args, {"revoked": revoked}, f"{revoked} token(s) revoked")


@_with_session
def cmd_session_revoke(args: argparse.Namespace, session) -> int:
    from app.services import sessions

    revoked = sessions.revoke_user_sessions(session, tenancy.user_by_email(session, args.user))
    return _emit(args, {"revoked": revoked}, f"{revoked} browser session(s) signed out")


@_with_session
def cmd_gc_blobs(args: argparse.Namespace, session) -> int:
    from app.blobstore import BlobStore
    from app.services import trips

    settings = get_settings()
    storage = trips.Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    orphans = trips.find_orphan_files(session, storage, args.older_than_s)
    if args.delete:
        trips.delete_orphan_files(storage, orphans)
    payload = {
        "orphans": [{"path": str(f.path), "bytes": f.size_bytes, "kind": f.kind} for f in orphans.files],
        "deleted": args.delete,
        "bytes": orphans.size_bytes,
    }
    lines = [f"  {f.kind:5} {f.size_bytes:>12} {f.path}" for f in orphans.files]
    verb = "deleted" if args.delete else "found (dry run; --delete removes them)"
    lines.append(
        f"{len(orphans.files)} orphan file(s), {orphans.size_bytes} bytes, older than {args.older_than_s:g} s {verb}"
    )
    return _emit(args, payload, "\n".join(lines))


@_with_session
def cmd_verify_blobs(args: argparse.Namespace, session) -> int:
    from app.blobstore import BlobStore
    from app.services import trips

    settings = get_settings()
    storage = trips.Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    found = trips.verify_stored_files(session, storage)
    bad = [
        {
            "path": str(f.path),
            "kind": f.kind,
            "problem": f.problem,
            "trip_ids": list(f.trip_ids),
            "expected_sha256": f.expected_sha256,
            "actual_sha256": f.actual_sha256,
        }
        for f in found.bad
    ]
    payload = {"bad": bad, "checked": found.checked, "unchecked_trip_ids": list(found.unchecked_trip_ids)}
    lines = [
        f"  {f.problem:7} {f.kind:5} {f.path} (trips {', '.join(map(str, f.trip_ids))})"
        + (f" sha256 {f.actual_sha256}, expected {f.expected_sha256}" if f.problem == "corrupt" else "")
        for f in found.bad
    ]
    lines.append(
        f"{found.checked} file(s) hashed, {len(found.bad)} missing or corrupt, "
        f"{len(found.unchecked_trip_ids)} trace(s) without a recorded checksum"
    )
    _emit(args, payload, "\n".join(lines))
    return 1 if found.bad else 0


def cmd_rescore(args: argparse.Namespace) -> int:
    """Queue every stored trip (of ``--fleet``, else of every fleet) for scoring again with what is current now:
    the engine of this version, the active fuel models, vehicle calibrations and eco libraries. A worker (the
    server's pool, ``ecoleaf worker`` or Celery) scores them; trips already queued, live or busy are left out."""
    from sqlalchemy import select

    from app.models import Fleet
    from app.services.scoring import enqueue_rescoring

    settings = get_settings()
    engine = make_engine(settings.sqlalchemy_url)
    factory = make_session_factory(engine)
    dispatch = None
    if settings.job_backend == "celery":  # published once committed; a refused publish waits for a restart
        from app.jobs.executor import CeleryExecutor

        dispatch = CeleryExecutor(factory).submit
    try:
        with unit_of_work(factory) as session:
            if args.fleet:
                fleets = [tenancy.fleet_by_name(session, args.fleet)]
            else:
                fleets = list(session.scalars(select(Fleet).order_by(Fleet.id)))
            queued = {f.name: len(enqueue_rescoring(session, f.id, dispatch=dispatch)) for f in fleets}
    except AppError as error:
        return _fail(args, error)
    finally:
        engine.dispose()
    total = sum(queued.values())
    lines = [f"  {name}: {n} trip(s)" for name, n in queued.items()]
    lines.append(f"{total} trip(s) queued for scoring again; a worker scores them")
    return _emit(args, {"queued": queued, "trips": total}, "\n".join(lines))


def _grace_s(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--older-than-s must be a number of seconds, got {text!r}"
        ) from None
    if not (value >= 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"--older-than-s must be finite and >= 0, got {text!r}")
    return value


def cmd_demo(args: argparse.Namespace) -> int:
    return run_demo(
        host=args.host,
        port=args.port,
        serve=not args.no_serve,
        as_json=args.json,
        synthetic=not args.no_synthetic,
    )


def _json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object for scripts")


def _owner_flags(parser: argparse.ArgumentParser) -> None:
    owner = parser.add_mutually_exclusive_group(required=True)
    owner.add_argument("--vehicle", type=int, metavar="ID", help="the vehicle owning the token")
    owner.add_argument("--user", metavar="EMAIL", help="the user owning the token")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("migrate", help="upgrade the database schema (alembic upgrade)")
    p.add_argument("--revision", default="head", help="target revision (default head)")
    _json_flag(p)
    p.set_defaults(func=cmd_migrate)

    p = subparsers.add_parser("serve", help="run the API server (uvicorn)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--log-level", default="info")
    p.set_defaults(func=cmd_serve)

    p = subparsers.add_parser("worker", help="run the job worker (local threads or a Celery worker)")
    p.add_argument("--threads", type=int, default=None, help="worker threads / Celery concurrency")
    p.add_argument(
        "--nice",
        type=int,
        choices=range(20),
        metavar="0-19",
        default=None,
        help="lower the worker's CPU priority by this much (default ECOLEAF_WORKER_NICE, 10; 0: unchanged)",
    )
    p.add_argument(
        "--sched-idle",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="run under Linux's SCHED_IDLE policy: the CPU only when nothing else wants it (default "
        "ECOLEAF_WORKER_SCHED_IDLE, true)",
    )
    p.add_argument(
        "--metrics-port",
        type=int,
        default=None,
        help="serve this worker's Prometheus metrics (its jobs' run and CPU time) on 127.0.0.1:PORT "
        "(the Celery backend: with PROMETHEUS_MULTIPROC_DIR, the sums over its pool's processes)",
    )
    p.set_defaults(func=cmd_worker)

    p = subparsers.add_parser("demo", help="demo fleet with real trips uploaded through the API, then serve")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--no-serve", action="store_true", help="stop after uploading instead of serving")
    p.add_argument("--no-synthetic", action="store_true", help="upload only the real captures")
    _json_flag(p)
    p.set_defaults(func=cmd_demo)

    fleet = subparsers.add_parser("fleet", help="manage fleets").add_subparsers(dest="action", required=True)
    p = fleet.add_parser("create", help="create a fleet")
    p.add_argument("name")
    _json_flag(p)
    p.set_defaults(func=cmd_fleet_create)

    vehicle = subparsers.add_parser("vehicle", help="manage vehicles").add_subparsers(
        dest="action", required=True
    )
    p = vehicle.add_parser("create", help="register a vehicle in a fleet")
    p.add_argument("--fleet", required=True, metavar="NAME")
    p.add_argument("--name", required=True)
    p.add_argument(
        "--profile", default=tenancy.DEFAULT_PROFILE, help="vehicle-dynamics profile (default diesel_mpv)"
    )
    p.add_argument("--vehicle-class", default=None, help="eco-library class (default: the profile name)")
    _json_flag(p)
    p.set_defaults(func=cmd_vehicle_create)

    driver = subparsers.add_parser("driver", help="manage drivers").add_subparsers(
        dest="action", required=True
    )
    p = driver.add_parser("create", help="register a driver in a fleet")
    p.add_argument("--fleet", required=True, metavar="NAME")
    p.add_argument("--name", required=True)
    _json_flag(p)
    p.set_defaults(func=cmd_driver_create)

    user = subparsers.add_parser("user", help="manage users").add_subparsers(dest="action", required=True)
    p = user.add_parser("create", help="create a user of a fleet")
    p.add_argument("--fleet", required=True, metavar="NAME")
    p.add_argument("--email", required=True)
    p.add_argument("--role", required=True, choices=ROLES)
    p.add_argument("--driver-id", type=int, default=None, help="the driver record of a user with role driver")
    p.add_argument(
        "--password-stdin", action="store_true", help="read the password from the first stdin line"
    )
    _json_flag(p)
    p.set_defaults(func=cmd_user_create)

    token = subparsers.add_parser("token", help="manage API tokens").add_subparsers(
        dest="action", required=True
    )
    p = token.add_parser("create", help="issue a token (printed once)")
    _owner_flags(p)
    _json_flag(p)
    p.set_defaults(func=cmd_token_create)
    p = token.add_parser("revoke", help="revoke every live token of a vehicle or user")
    _owner_flags(p)
    _json_flag(p)
    p.set_defaults(func=cmd_token_revoke)

    browser = subparsers.add_parser("session", help="manage browser sessions").add_subparsers(
        dest="action", required=True
    )
    p = browser.add_parser("revoke", help="sign a user out of every browser (their live sessions end)")
    p.add_argument("--user", required=True, metavar="EMAIL", help="the user whose sessions end")
    _json_flag(p)
    p.set_defaults(func=cmd_session_revoke)

    p = subparsers.add_parser(
        "gc-blobs",
        help="list (or --delete) raw blobs and trace files no trip references (dry run by default)",
    )
    p.add_argument(
        "--older-than-s",
        type=_grace_s,
        default=3600.0,
        metavar="S",
        help="only files last modified more than S seconds ago, so uploads in flight are spared (default 3600)",
    )
    p.add_argument("--delete", action="store_true", help="remove the orphans instead of only listing them")
    _json_flag(p)
    p.set_defaults(func=cmd_gc_blobs)

    p = subparsers.add_parser(
        "rescore",
        help="queue every stored trip (or a fleet's) for scoring again with the current engine and models",
    )
    p.add_argument("--fleet", default=None, metavar="NAME", help="only this fleet's trips")
    _json_flag(p)
    p.set_defaults(func=cmd_rescore)

    p = subparsers.add_parser(
        "verify-blobs",
        help="hash every stored blob and trace and list those missing or corrupt (exit 1 if any)",
    )
    _json_flag(p)
    p.set_defaults(func=cmd_verify_blobs)


def _wait_until_scored(
    client, admin_token: str, *, as_json: bool, wait: bool = True, timeout_s: float = 600.0
) -> dict[str, int]:
    """Poll the trip list until no demo trip is queued or processing (or ``timeout_s`` passed; at once unless
    ``wait``); the number of trips per status."""
    import time

    deadline = time.monotonic() + timeout_s
    headers = {"Authorization": f"Bearer {admin_token}"}
    shown = None
    while True:
        items = client.get("/api/v1/trips", params={"limit": 500}, headers=headers).json()["items"]
        counts: dict[str, int] = {}
        for trip in items:
            counts[trip["status"]] = counts.get(trip["status"], 0) + 1
        busy = counts.get("queued", 0) + counts.get("processing", 0)
        if not as_json and busy and busy != shown:
            print(f"  scoring: {busy} of {len(items)} trips to go", flush=True)
            shown = busy
        if not busy or not wait or time.monotonic() > deadline:
            if busy and not wait and not as_json:
                print(
                    f"  {busy} trips wait for a worker: run `ecoleaf worker` (ECOLEAF_WORKERS=0)", flush=True
                )
            return counts
        time.sleep(0.5)


def _jobs_pending(factory) -> int:
    """Jobs queued or running in the demo's database."""
    from sqlalchemy import func, select

    from app.models import Job

    with factory() as session:
        return session.scalar(select(func.count()).where(Job.status.in_(("queued", "running")))) or 0


def _calibrate_real_cars(
    client,
    admin_token: str,
    vehicle_ids: list[int],
    url: str,
    *,
    as_json: bool,
    wait: bool,
    timeout_s: float = 600.0,
) -> list[dict]:
    """Calibrate each real demo car from its own logs and score its trips again with the calibration (``POST
    /api/v1/vehicles/{id}/calibration?rescore=true``), unless it has an active calibration already (a re-run); waits
    (``wait``) until the calibration jobs and the re-scoring are done. One summary per car: the version's status,
    fuel model and held-out replay error, or why it was not made."""
    import time

    headers = {"Authorization": f"Bearer {admin_token}"}
    requested = {}
    for vid in vehicle_ids:
        detail = client.get(f"/api/v1/vehicles/{vid}", headers=headers).json()
        if detail.get("calibration") is None:
            r = client.post(
                f"/api/v1/vehicles/{vid}/calibration", params={"rescore": "true"}, headers=headers
            )
            if r.status_code == 202:
                requested[vid] = r.json()["job_id"]
            elif not as_json:
                print(f"  vehicle {vid}: no calibration ({r.json().get('detail')})", flush=True)
    if wait and requested:
        engine = make_engine(url)
        try:
            factory = make_session_factory(engine)
            deadline = time.monotonic() + timeout_s
            while _jobs_pending(factory) and time.monotonic() < deadline:
                time.sleep(0.5)
        finally:
            engine.dispose()
    out = []
    for vid in vehicle_ids:
        listing = client.get(f"/api/v1/vehicles/{vid}/calibrations", headers=headers).json()
        job = next((j for j in listing["jobs"] if j["job_id"] == requested.get(vid)), None)
        active = next((c for c in listing["items"] if c["active"]), None)
        summary = {"vehicle_id": vid, "job": job, "calibration": None}
        if active is not None:
            replay = active.get("replay_error") or {}
            summary["calibration"] = {
                k: active[k] for k in ("version", "status", "fuel_type", "base_profile", "n_minutes")
            } | {
                "fuel_model": active["fuel_model"]["name"],
                "replay_per_trip_pct": [r["trip_pct"] for r in replay.get("per_trip_pct") or ()],
            }
        out.append(summary)
        if as_json:
            continue
        if active is not None:
            c = summary["calibration"]
            replay = ", ".join(f"{e:+.1f} %" for e in c["replay_per_trip_pct"] if e is not None)
            print(
                f"  vehicle {vid} calibrated from its logs: version {c['version']}, {c['status']}, "
                f"{c['fuel_type']} on {c['base_profile']}, fuel model {c['fuel_model']}, "
                f"{c['n_minutes']:.0f} min" + (f", held-out replay per trip {replay}" if replay else ""),
                flush=True,
            )
        elif job is not None:
            print(
                f"  vehicle {vid}: calibration {job['status']} {job.get('error') or ''}".rstrip(), flush=True
            )
    return out


def run_demo(*, host: str, port: int, serve: bool, as_json: bool, synthetic: bool = True) -> int:
    """Migrate, seed the demo fleet, start uvicorn, upload the demo files over HTTP, wait until they are scored,
    then keep serving."""
    import time

    import httpx
    import uvicorn

    from app.main import create_app
    from app.services.demo import REAL_VEHICLES, demo_dbcs, demo_files, seed_demo_fleet

    began = time.monotonic()
    settings = get_settings()
    migrate(settings.sqlalchemy_url)
    engine = make_engine(settings.sqlalchemy_url)
    with unit_of_work(make_session_factory(engine)) as session:
        demo = seed_demo_fleet(session)
    engine.dispose()
    if demo.stale_real_trips and not as_json:
        print(
            f"  note: {demo.stale_real_trips} trips of the real logs from an earlier demo stay on the synthetic "
            "vehicles (the real cars are vehicles of their own now); remove ./var for a fresh demo",
            flush=True,
        )

    server = uvicorn.Server(uvicorn.Config(create_app(settings), host=host, port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, name="ecoleaf-demo-server", daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            print(f"error: the server did not start on {host}:{port}", file=sys.stderr)
            return 1
        time.sleep(0.05)
    base = f"http://{host}:{port}"
    uploads = []
    with httpx.Client(base_url=base, timeout=300) as client:
        admin = {"Authorization": f"Bearer {demo.admin_token}"}
        dbcs = []
        for index, filename, text in demo_dbcs():  # before the uploads: their CAN logs are read with it
            r = client.put(
                f"/api/v1/vehicles/{demo.vehicle_ids[index]}/dbc",
                json={"filename": filename, "dbc": text},
                headers=admin,
            )
            if r.status_code not in (200, 201):
                print(f"error: the demo DBC {filename} was refused: {r.text}", file=sys.stderr)
                return 1
            columns = sorted({m["column"] for m in r.json()["mapped"]})
            dbcs.append({"vehicle_id": demo.vehicle_ids[index], "filename": filename, "columns": columns})
            if not as_json:
                print(f"  {filename} for vehicle {demo.vehicle_ids[index]}: {', '.join(columns)}", flush=True)
        for item in demo_files(settings.data_dir / "demo", synthetic=synthetic):
            token = demo.vehicle_tokens[item.vehicle_index]
            fields = {"driver_id": str(demo.driver_ids[item.driver_index % len(demo.driver_ids)])}
            if item.started_at is not None:
                fields["started_at"] = item.started_at.isoformat()
            r = client.post(
                "/api/v1/trips",
                files={"file": (item.filename, item.data)},
                data=fields,
                headers={"Authorization": f"Bearer {token}", "Idempotency-Key": f"demo-{item.filename}"},
            )
            body = r.json()
            uploads.append({"file": item.filename, "status_code": r.status_code, **body})
            if not as_json:
                if r.status_code in (200, 202):
                    outcome = f"trip {body['id']} {body['status']}"
                elif body.get("code") == "idempotency-key-reused":
                    outcome = "an earlier version of this file was uploaded by a previous demo run"
                else:
                    outcome = body.get("detail")
                print(f"  {item.filename}: {r.status_code} {outcome}", flush=True)
        # a worker of this process scores them (or Celery's); with ECOLEAF_WORKERS=0 a separate `ecoleaf worker` does
        scoring_here = settings.jobs_inline or settings.job_backend == "celery" or settings.workers > 0
        statuses = _wait_until_scored(client, demo.admin_token, as_json=as_json, wait=scoring_here)
        # the real cars are not the profiles: each gets its own calibration, and its trips are scored with it
        calibrations = _calibrate_real_cars(
            client,
            demo.admin_token,
            [demo.vehicle_ids[k] for k in REAL_VEHICLES],
            settings.sqlalchemy_url,
            as_json=as_json,
            wait=scoring_here,
        )
    summary = {
        "url": base,
        "docs": f"{base}/docs",
        "login": {"url": f"{base}/login", "email": demo.admin_email, "password": demo.admin_password},
        "admin_token": demo.admin_token,
        "vehicle_tokens": dict(zip(map(str, demo.vehicle_ids), demo.vehicle_tokens, strict=True)),
        "dbcs": dbcs,
        "uploads": uploads,
        "calibrations": calibrations,
        "trips": statuses,
        "drivers": len(demo.driver_ids),
        "duration_s": round(time.monotonic() - began, 1),
    }
    if as_json:
        print(json.dumps(summary), flush=True)
    else:
        scored = ", ".join(f"{n} {status}" for status, n in sorted(statuses.items()))
        print(
            f"\n{len(demo.driver_ids)} drivers, trips {scored or 'none'}; ready in {summary['duration_s']:.0f} s"
            f"\necoleaf demo ready at {base}  (dashboard: {base}/fleet, API docs: {base}/docs)\n"
            f"  sign in:     {base}/login  as {demo.admin_email} / {demo.admin_password}\n"
            f"  admin token: {demo.admin_token}\n"
            f"  try:         curl -H 'Authorization: Bearer {demo.admin_token}' {base}/api/v1/trips\n",
            flush=True,
        )
    if serve:
        try:
            thread.join()
        except KeyboardInterrupt:
            pass
    server.should_exit = True
    thread.join(timeout=30)
    accepted = all(
        u["status_code"] in (200, 202) or u.get("code") == "idempotency-key-reused" for u in uploads
    )
    return 0 if accepted else 1
