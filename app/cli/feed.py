"""``ecoleaf feed``: stream a CAN bus or a replayed log to the server; ``ecoleaf sim-ecu``: a simulated ECU.

``ecoleaf feed --server URL --token TOKEN --log FILE [--speed 20x|max]`` or ``--interface socketcan --channel
can0`` (any python-can interface); docs/operations.md "Running a feeder" and docs/api.md "Streaming".
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path

from app.feeder.sources import parse_speed


def _hex_list(text: str) -> list[int]:
    try:
        return [int(p, 16) for p in text.replace(" ", "").split(",") if p]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a comma-separated list of hex PIDs (0D,0C)"
        ) from None


def _pair(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"{text!r} is not KEY=VALUE")
    return key, value


def _speed(text: str) -> float | None:
    try:
        return parse_speed(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _span(text: str) -> tuple[float, float]:
    a, sep, b = text.partition(":")
    try:
        lo, hi = float(a), float(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not FROM_S:TO_S") from None
    if not sep or not hi > lo:
        raise argparse.ArgumentTypeError(f"{text!r} is not FROM_S:TO_S with TO_S > FROM_S")
    return lo, hi


def _bus_value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def load_sim_trip(spec: str, duration_s: float, seed: int):
    """A road name (``highway``, ``rural``, ``urban``, ``congested``): a synthetic trip; else a trace file."""
    from app.engine.synth.traffic import ROADS

    if spec in ROADS:
        import numpy as np

        from app.engine.synth.traffic import make_trip

        trace, _ = make_trip(spec, duration_s, rng=np.random.default_rng(seed))
        return trace
    from app.ingest import read_trace

    return read_trace(spec).data


def _install_stop(stop) -> None:
    def handler(signum, frame) -> None:
        stop()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def run_feed(args: argparse.Namespace) -> int:
    from app.feeder.feeder import Feeder, FeedOptions, Reporter
    from app.feeder.sources import BusSource, LogSource

    token = args.token
    if args.token_file is not None:
        token = Path(args.token_file).read_text().strip()
    if not token:
        print("ecoleaf feed: --token or --token-file is required", file=sys.stderr)
        return 2
    reporter = Reporter(json_lines=args.json)
    try:
        if args.log is not None:
            source = LogSource(args.log, speed=args.speed)
        else:
            poll = None
            if not args.no_poll:
                poll = {
                    "rate_hz": args.rate_hz,
                    "pids": args.pids,
                    "pids_per_request": args.pids_per_request,
                    "timeout_s": args.obd_timeout_s,
                    "slow_every_s": args.slow_every_s,
                    "read_vin": not args.no_vin,
                }
            kwargs = {k: _bus_value(v) for k, v in args.bus_arg}
            if args.bitrate is not None:
                kwargs["bitrate"] = args.bitrate
            source = BusSource(args.interface, args.channel, bus_kwargs=kwargs, poll=poll)
    except (FileNotFoundError, ValueError) as exc:
        print(f"ecoleaf feed: {exc}", file=sys.stderr)
        return 2
    options = FeedOptions(
        server=args.server,
        token=token,
        state_dir=Path(args.state_dir),
        batch_s=args.batch_s,
        max_batch=args.max_batch,
        compress=not args.no_gzip,
        stream_transport=args.transport,
        http_timeout_s=args.http_timeout_s,
        max_backoff_s=args.max_backoff_s,
        progress_s=args.progress_s,
        drain_timeout_s=args.drain_timeout_s,
        restart_log=args.restart_log,
        dbc=args.dbc,
        dbc_map={signal_name: column for signal_name, column in args.dbc_map},
    )
    sim = None
    if args.sim is not None:
        if args.interface != "virtual":
            print("ecoleaf feed: --sim needs --interface virtual", file=sys.stderr)
            return 2
        from app.feeder.sim_ecu import SimEcu

        sim = SimEcu(
            load_sim_trip(args.sim, args.sim_duration_s, 0),
            channel=args.channel,
            speed=args.sim_speed or 1.0,
            loop=True,
        )
        sim.start()
    try:
        feeder = Feeder(options, source, reporter)
    except ValueError as exc:
        print(f"ecoleaf feed: {exc}", file=sys.stderr)
        return 2
    _install_stop(feeder.stop)
    try:
        from app.ingest import IngestError

        try:
            return feeder.run()
        except IngestError as exc:  # a DBC that does not load
            print(f"ecoleaf feed: {exc}", file=sys.stderr)
            return 2
    finally:
        if sim is not None:
            sim.stop()


def run_sim(args: argparse.Namespace) -> int:
    import threading

    from app.feeder.sim_ecu import SimEcu

    trip = load_sim_trip(args.trip or args.synth, args.duration_s, args.seed)
    sim = SimEcu(
        trip,
        interface=args.interface,
        channel=args.channel,
        speed=args.speed or 1.0,
        ecu_id=args.ecu_id,
        loop=args.loop,
        dropouts=args.dropout,
        silent=args.silent,
        refuse=args.refuse or (),
        negative=not args.no_negative,
        vin=args.vin,
        radar=not args.no_radar,
    )
    done = threading.Event()
    _install_stop(done.set)
    sim.start()
    names = ", ".join(f"0x{p:02X} {c}" for p, c in sorted(sim.pids.items()))
    print(
        f"sim-ecu: ECU 0x{sim.ecu_id:X} on {args.interface}:{args.channel}, trip {sim.duration_s:.0f} s at "
        f"{sim.speed:g}x{' (looping)' if sim.loop else ''}; PIDs {names}",
        file=sys.stderr,
    )
    try:
        while not done.wait(0.2):
            if sim.finished:
                break
    finally:
        sim.stop()
    print(f"sim-ecu: {dict(sim.counts)}", file=sys.stderr)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "feed",
        help="stream a CAN bus or a CAN log to the server (durable spool, resends after cuts and restarts)",
        description=__doc__,
    )
    p.add_argument("--server", required=True, help="ecoleaf base URL, e.g. https://ecoleaf.example.com")
    p.add_argument(
        "--token", default=os.environ.get("ECOLEAF_FEED_TOKEN"), help="vehicle token (or ECOLEAF_FEED_TOKEN)"
    )
    p.add_argument(
        "--token-file", help="read the vehicle token from this file (keeps it out of the process list)"
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--log", help="replay a CAN log (any format can.LogReader reads: .log .asc .blf .trc .csv ...)"
    )
    src.add_argument(
        "--interface", help="live bus: a python-can interface (socketcan, pcan, kvaser, virtual, ...)"
    )
    p.add_argument("--channel", help="the bus channel (can0, PCAN_USBBUS1, a virtual channel name)")
    p.add_argument(
        "--bitrate", type=int, help="bus bitrate [bit/s] where the interface sets it (500000 for OBD-II)"
    )
    p.add_argument(
        "--bus-arg",
        type=_pair,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="another keyword argument of can.Bus (repeatable)",
    )
    p.add_argument(
        "--speed", type=_speed, default=1.0, help="log replay speed: 1x (real time, default), 20x, max"
    )
    p.add_argument(
        "--restart-log", action="store_true", help="feed the log from its start again (new session)"
    )
    p.add_argument("--no-poll", action="store_true", help="live bus: listen only, send no OBD-II requests")
    p.add_argument("--rate-hz", type=float, default=5.0, help="OBD-II poll cycles per second (default 5)")
    p.add_argument(
        "--pids", type=_hex_list, help="service 01 PIDs to ask, hex (default: every decodable one supported)"
    )
    p.add_argument("--pids-per-request", type=int, default=1, help="PIDs per request, 1..6 (default 1)")
    p.add_argument("--obd-timeout-s", type=float, default=0.1, help="wait for the answers to a request [s]")
    p.add_argument(
        "--slow-every-s", type=float, default=10.0, help="period of slow PIDs (temperatures ...) [s]"
    )
    p.add_argument("--no-vin", action="store_true", help="do not ask the VIN (service 09 PID 02)")
    p.add_argument("--dbc", help="DBC file for manufacturer signals (radar, IMU) onto canonical columns")
    p.add_argument(
        "--dbc-map",
        type=_pair,
        action="append",
        default=[],
        metavar="SIGNAL=COLUMN",
        help="map a DBC signal onto a canonical column (repeatable)",
    )
    p.add_argument(
        "--state-dir",
        default=os.environ.get("ECOLEAF_FEEDER_STATE_DIR", "var/feeder"),
        help="spool folder, one per feeder (default var/feeder or ECOLEAF_FEEDER_STATE_DIR)",
    )
    p.add_argument(
        "--batch-s", type=float, default=1.0, help="send at least every this many seconds (default 1)"
    )
    p.add_argument("--max-batch", type=int, default=2000, help="largest batch [samples] (default 2000)")
    p.add_argument("--no-gzip", action="store_true", help="send the body uncompressed")
    p.add_argument(
        "--transport",
        choices=("auto", "ws", "http"),
        default=os.environ.get("ECOLEAF_FEED_TRANSPORT", "auto"),
        help="ws: one WebSocket to /api/v1/stream/ws; auto: the WebSocket, POSTs while the server has none; "
        "http: a POST per batch (default: $ECOLEAF_FEED_TRANSPORT, else auto)",
    )
    p.add_argument("--http-timeout-s", type=float, default=15.0, help="HTTP request timeout [s]")
    p.add_argument("--max-backoff-s", type=float, default=60.0, help="longest wait between retries [s]")
    p.add_argument(
        "--drain-timeout-s", type=float, help="a finished log: stop waiting for acknowledgements after this"
    )
    p.add_argument("--progress-s", type=float, help="progress line period [s] (0.5 on a terminal, else 10)")
    p.add_argument(
        "--sim",
        metavar="ROAD|FILE",
        help="with --interface virtual: run a simulated ECU in this process (a road of make_trip or a trace)",
    )
    p.add_argument("--sim-speed", type=_speed, default=1.0, help="the simulated trip's speed (default 1x)")
    p.add_argument(
        "--sim-duration-s", type=float, default=600.0, help="the simulated synthetic trip's length [s]"
    )
    p.add_argument("--json", action="store_true", help="JSON lines on stdout (progress, problems, done)")
    p.set_defaults(func=run_feed)

    s = subparsers.add_parser(
        "sim-ecu",
        help="a simulated OBD-II ECU and radar on a python-can bus (tests, demos)",
        description="Answer OBD-II requests from a synthetic or recorded trip (app/feeder/sim_ecu.py).",
    )
    trip = s.add_mutually_exclusive_group()
    trip.add_argument(
        "--synth", default="highway", help="a synthetic trip on this road (highway, rural, urban, congested)"
    )
    trip.add_argument("--trip", help="a recorded trip (any file ecoleaf ingest reads)")
    s.add_argument("--duration-s", type=float, default=600.0, help="synthetic trip length [s]")
    s.add_argument("--seed", type=int, default=0, help="synthetic trip seed")
    s.add_argument(
        "--interface", default="virtual", help="python-can interface (default virtual: this process only)"
    )
    s.add_argument("--channel", default="ecoleaf-sim", help="bus channel (default ecoleaf-sim)")
    s.add_argument("--speed", type=_speed, default=1.0, help="trip clock: 1x real time, 20x ...")
    s.add_argument(
        "--ecu-id", type=lambda v: int(v, 16), default=0x7E8, help="response identifier, hex (default 7E8)"
    )
    s.add_argument("--loop", action="store_true", help="start the trip again at its end")
    s.add_argument(
        "--dropout",
        type=_span,
        action="append",
        default=[],
        metavar="FROM_S:TO_S",
        help="trip-time window without answers (repeatable)",
    )
    s.add_argument("--silent", action="store_true", help="answer nothing (a dead ECU)")
    s.add_argument("--refuse", type=_hex_list, help="PIDs listed as supported but refused (7F 01 31), hex")
    s.add_argument(
        "--no-negative", action="store_true", help="stay silent instead of sending negative responses"
    )
    s.add_argument("--no-radar", action="store_true", help="send no radar/IMU frames")
    s.add_argument("--vin", default="WEC1EAF5SM0000001", help="VIN answered to service 09 PID 02")
    s.set_defaults(func=run_sim)
