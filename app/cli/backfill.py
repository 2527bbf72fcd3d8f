"""``ecoleaf backfill-trip-totals [--no-quality] [--batch N] [--json]``: totals for trips scored before 0005.

Migration 0005 added the per-trip totals the fleet reports sum (leaf counts, observed, eco and saved litres,
scored distance) and the data-quality grade; the scoring job writes them from then on. Trips scored before have
minute rows but NULL totals, and count as trips without scored minutes in the overview, the driver profiles
and the exports until this command gives them their totals from those minute rows, with the helper the scoring
job uses (``app.services.trip_totals``). It also grades each such trip from its stored trace and minutes
(``--no-quality`` skips that; a trip whose trace is gone is listed and keeps no grade). Run it once after
``ecoleaf migrate``; it commits every ``--batch`` trips, may be interrupted and run again, and a second run
finds nothing to do.
"""

from __future__ import annotations

import argparse
import json


def run(args: argparse.Namespace) -> int:
    from app.blobstore import BlobStore
    from app.config import get_settings
    from app.db import make_engine, make_session_factory, unit_of_work
    from app.services.quality import stored_trip_grader
    from app.services.trip_totals import backfill_trip_totals
    from app.services.trips import Storage

    settings = get_settings()
    storage = Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    engine = make_engine(settings.sqlalchemy_url)
    try:
        with unit_of_work(make_session_factory(engine)) as session:
            result = backfill_trip_totals(
                session,
                batch=args.batch,
                quality=None if args.no_quality else stored_trip_grader(storage),
                commit=session.commit,
            )
    finally:
        engine.dispose()
    if args.json:
        print(
            json.dumps(
                {
                    "totals": result.totals,
                    "quality": result.quality,
                    "quality_skipped": [{"trip_id": t, "reason": why} for t, why in result.quality_skipped],
                }
            )
        )
        return 0
    print(f"{result.totals} trip(s) given their totals, {result.quality} graded")
    for trip_id, why in result.quality_skipped:
        print(f"  trip {trip_id} not graded: {why}")
    return 0


def _batch(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--batch must be an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"--batch must be >= 1, got {text!r}")
    return value


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "backfill-trip-totals",
        help="give trips scored before migration 0005 their stored totals and quality grade",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--no-quality", action="store_true", help="only the totals, no quality grades")
    p.add_argument("--batch", type=_batch, default=500, help="trips per commit (default %(default)s)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)
