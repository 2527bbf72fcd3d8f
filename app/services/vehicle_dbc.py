"""A vehicle's DBC file: the manufacturer and logger signals of its CAN uploads.

An OBD-II log needs no DBC (the service decodes service 01 itself), but a CAN log's other frames — a radar's gap
and relative speed, the pedal on the powertrain bus, a logger's GNSS altitude and pitch (the road grade) — are
only signals with the car's or the logger's DBC. A manager saves it per vehicle; every later upload of that
vehicle is read with it (``read_trace(options={"dbc_text": ..., "dbc_map": ...})``, :func:`ingest_options`);
trips already stored keep what they were read with until they are read again (:mod:`app.services.reread`).

The file is checked when it is saved, so an upload never meets a DBC it cannot use: it must parse (cantools,
non-strict: overlapping signals are allowed, as real OEM files have them), every signal that maps onto a
canonical column by its name and unit (``road_grade [deg]``, ``altitude [m]``) or through ``dbc_map`` must have
a unit the unit table knows for that column, and every ``dbc_map`` entry must name a signal of the file and a
canonical column. The answer lists which signal of which frame becomes which column, so the user sees what the
file will give before the first upload.
"""

from __future__ import annotations

import hashlib
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.errors import NotFound, UnprocessableContent
from app.ingest import IngestError
from app.ingest.canlog import dbc_conversion, parse_dbc_text
from app.models import Vehicle, VehicleDbc
from app.services.auth import Principal
from app.services.tenancy import get_vehicle

#: Largest DBC accepted [characters] (OEM powertrain files run to a few MB; the file is kept in the database):
#: the request model's limit (app/schemas/vehicle_dbc.py), a 422 validation-error beyond it.
MAX_DBC_CHARS = 4 * 1024 * 1024


def mapped_signals(content: str, dbc_map: dict[str, str]) -> tuple[list[dict[str, Any]], int]:
    """(the signals that become canonical columns [{frame_id, message, signal, unit, column}], number of
    messages); UnprocessableContent naming what is wrong (module docstring)."""
    try:
        db = parse_dbc_text(content)
    except IngestError as exc:
        raise UnprocessableContent(exc.detail, code="bad-dbc", location="dbc") from exc
    names = {sig.name for message in db.messages for sig in message.signals}
    for name in dbc_map:
        if name not in names:
            raise UnprocessableContent(
                f"dbc_map names the signal {name!r}, which the DBC does not define.",
                code="bad-dbc-map",
                location=f"dbc_map.{name}",
            )
    mapped = []
    for message in db.messages:
        for sig in message.signals:
            try:
                conv = dbc_conversion(sig, dbc_map)
            except ValueError as exc:  # dbc_map's target is not a canonical column
                raise UnprocessableContent(
                    f"dbc_map maps {sig.name!r} onto {dbc_map[sig.name]!r}, which is not a canonical column "
                    "(docs/nomenclature.md).",
                    code="bad-dbc-map",
                    location=f"dbc_map.{sig.name}",
                ) from exc
            except IngestError as exc:  # a known quantity with a unit the table does not know
                raise UnprocessableContent(
                    f"signal {sig.name} of frame 0x{message.frame_id:X} ({message.name}): {exc.detail}",
                    code="bad-dbc-unit",
                    location=f"dbc.{message.name}.{sig.name}",
                ) from exc
            if conv is not None:
                mapped.append(
                    {
                        "frame_id": message.frame_id,
                        "message": message.name,
                        "signal": sig.name,
                        "unit": sig.unit or "",
                        "column": conv.column,
                    }
                )
    return mapped, len(db.messages)


def summary(row: VehicleDbc) -> dict[str, Any]:
    """The API's view of a stored DBC (what it maps, not its text)."""
    mapped, n_messages = mapped_signals(row.content, dict(row.dbc_map or {}))
    return {
        "vehicle_id": row.vehicle_id,
        "filename": row.filename,
        "sha256": row.sha256,
        "size_chars": len(row.content),
        "dbc_map": dict(row.dbc_map or {}),
        "messages": n_messages,
        "mapped": mapped,
        "created_at": row.created_at,
        "updated_at": row.updated_at,
    }


def put_dbc(
    session: Session,
    principal: Principal,
    vehicle_id: int,
    filename: str,
    content: str,
    dbc_map: dict[str, str],
) -> tuple[VehicleDbc, bool]:
    """Save (or replace) the vehicle's DBC after checking it; returns (row, created)."""
    vehicle = get_vehicle(session, principal, vehicle_id)
    mapped_signals(content, dbc_map)  # refuses what an upload could not use
    row = session.get(VehicleDbc, vehicle.id)
    created = row is None
    if row is None:
        row = VehicleDbc(vehicle_id=vehicle.id)
        session.add(row)
    row.filename = filename
    row.content = content
    row.sha256 = hashlib.sha256(content.encode("utf-8")).hexdigest()
    row.dbc_map = dict(dbc_map)
    session.flush()
    return row, created


def get_dbc(session: Session, principal: Principal, vehicle_id: int) -> VehicleDbc:
    vehicle = get_vehicle(session, principal, vehicle_id)
    row = session.get(VehicleDbc, vehicle.id)
    if row is None:
        raise NotFound(f"Vehicle {vehicle_id} has no DBC.", code="no-dbc")
    return row


def delete_dbc(session: Session, principal: Principal, vehicle_id: int) -> None:
    session.delete(get_dbc(session, principal, vehicle_id))
    session.flush()


def decoded_columns(
    session: Session, vehicle_ids: list[int]
) -> dict[int, tuple[str, list[str], dict[str, str]]]:
    """{vehicle id: (its DBC's file name, the canonical columns the DBC gives, its ``dbc_map``)} of those vehicles
    that have one (the dashboard's vehicle cards)."""
    if not vehicle_ids:
        return {}
    rows = session.scalars(select(VehicleDbc).where(VehicleDbc.vehicle_id.in_(vehicle_ids))).all()
    out = {}
    for row in rows:
        mapped, _ = mapped_signals(row.content, dict(row.dbc_map or {}))
        out[row.vehicle_id] = (row.filename, sorted({m["column"] for m in mapped}), dict(row.dbc_map or {}))
    return out


def ingest_options(session: Session, vehicle: Vehicle) -> dict[str, object]:
    """``read_trace`` options of the vehicle's DBC (``dbc_text``, ``dbc_map``), or none."""
    row = session.get(VehicleDbc, vehicle.id)
    if row is None:
        return {}
    return {"dbc_text": row.content, "dbc_map": dict(row.dbc_map or {})}
