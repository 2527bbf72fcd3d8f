"""``GET /vehicles/{id}/validation`` (a vehicle's PEMS validations, pooled) and ``GET /pems/{id}`` (one).

The thesis checked the OBD fuel against a portable emission measurement system before trusting it (§3.2,
eqs. 35–38, figs. 12–14); these pages show what the API stores of such checks, with the thesis's figures:

- ``/pems/{id}`` is ``GET /api/v1/pems/{id}``: the alignment (clock lag and speed correlation, exhaust delay and
  fuel correlation, the lags searched), the fuel of the carbon balance (eq. 35: carbon fraction, density), OBD
  against PEMS litres over the common time and FC_diff (eq. 36) with its sign, the trip's verdict in words, the
  caveats, and the figures: the 3-min slots' litres (fig. 12 per slot), the ECMF of the slot errors per slot
  length (fig. 13) and the error classes by the slot's median RPM (fig. 14). A refused alignment shows its
  reason, the best lag and correlation found and the lags searched, and no figure.
- ``/vehicles/{id}/validation`` is ``GET /api/v1/vehicles/{id}/pems``: the verdict pooled over the vehicle's
  trips (per trip its newest validation not refused), OBD against PEMS litres and FC_diff per trip (fig. 12),
  the pooled slot errors' ECMF (fig. 13), the pooled RPM bands (fig. 14: each trip's band counts summed), the
  refused trips with their reasons and every validation of those trips (older uploads included).

Admins, managers and viewers read them (a driver gets 403, a vehicle or validation of another fleet 404); the
trip page links its validations and offers admins and managers the PEMS upload (static/pems-upload.js).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import Response

from app.api.deps import RowId, SessionDep
from app.errors import Forbidden
from app.frontend import figures
from app.frontend.dashboard import render_page
from app.frontend.shell import PageLogin
from app.models import Trip, Vehicle
from app.services import pems, tenancy
from app.services.auth import Principal

router = APIRouter(include_in_schema=False)

READERS = ("admin", "manager", "viewer")


def _staff(principal: Principal) -> None:
    if not principal.has_role(*READERS):
        raise Forbidden("PEMS validations are for admins, managers and viewers.")


def validation_view(row, trip: Trip) -> dict[str, Any]:
    """A stored validation as ``GET /api/v1/pems/{id}`` gives it (its ``results`` and the row's columns)."""
    r = row.results
    source = r.get("pems") or {}
    return {
        "id": row.id,
        "trip_id": row.trip_id,
        "vehicle_id": trip.vehicle_id,
        "created_at": row.created_at,
        "fuel_type": row.fuel_type or r.get("fuel", ""),
        "carbon_mass_fraction": r.get("carbon_mass_fraction"),
        "fuel_density_g_per_l": r.get("fuel_density_g_per_l"),
        "refused": r.get("refused"),
        "message": r.get("message", ""),
        "verdict": r.get("verdict"),
        "lag_s": r.get("lag_s"),
        "correlation": r.get("correlation"),
        "fuel_lag_s": r.get("fuel_lag_s"),
        "fuel_correlation": r.get("fuel_correlation"),
        "overlap_s": r.get("overlap_s"),
        "centre_s": r.get("centre_s", 0.0),
        "search_s": r.get("search_s") or [None, None],
        "obd_l": r.get("obd_l"),
        "pems_l": r.get("pems_l"),
        "fc_diff": r.get("fc_diff"),
        "bias": r.get("bias"),
        "common_s": r.get("common_s"),
        "slots": r.get("slots") or [],
        "rpm_slot_s": r.get("rpm_slot_s"),
        "rpm_bands": r.get("rpm_bands") or [],
        "warnings": r.get("warnings") or [],
        "pems": {
            "filename": row.pems_filename,
            "sha256": row.pems_sha256,
            "size_bytes": source.get("size_bytes"),
            "started_at": source.get("started_at"),
            "duration_s": source.get("duration_s"),
            "sample_step_s": source.get("sample_step_s"),
            "mass_rates": source.get("mass_rates") or {},
            "problems": source.get("problems") or [],
        },
    }


def pooled_bands(validations: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Fig. 14 over several trips: each band's slot counts (n · pmf) summed over the trips, as shares again."""
    bands: dict[tuple[float, float | None], dict[str, Any]] = {}
    for v in validations:
        for b in v["rpm_bands"]:
            key = (b["rpm_low"], b["rpm_high"])
            entry = bands.setdefault(
                key, {**b, "n": 0, "counts": [0.0] * len(b["pmf"]), "pmf": [None] * len(b["pmf"])}
            )
            for k, p in enumerate(b["pmf"]):
                if p is not None:
                    entry["counts"][k] += p * b["n"]
            entry["n"] += b["n"]
    out = []
    for entry in sorted(bands.values(), key=lambda e: e["rpm_low"]):
        counts = entry.pop("counts")
        entry["pmf"] = [c / entry["n"] if entry["n"] else None for c in counts]
        entry["median_err"] = None  # a median does not pool
        out.append(entry)
    return out


def _slot_label(t_start_s: float, slot_s: float) -> str:
    return f"{t_start_s / 60:.0f}–{(t_start_s + slot_s) / 60:.0f} min"


def validation_figures(v: dict[str, Any]) -> dict[str, figures.Figure | None]:
    """The figures of one validation (none when refused)."""
    if v["refused"] is not None or not v["slots"]:
        return {"litres": None, "ecmf": None, "rpm": None}
    rpm_slot = v["rpm_slot_s"] or 180.0
    per = next((s for s in v["slots"] if s["slot_s"] == rpm_slot), v["slots"][-1])
    threshold = (v["verdict"] or {}).get("threshold", 0.08)
    quantile = (v["verdict"] or {}).get("quantile", 0.9)
    return {
        "litres": figures.pems_litres(
            "pems-litres",
            [_slot_label(t, per["slot_s"]) for t in per["t_start_s"]],
            per["obd_l"],
            per["pems_l"],
            fc_diff=per["errors"],
            x_title=f"{figures.slot_words(per['slot_s'])} slot of the trip [min]",
            label=f"OBD against PEMS fuel in each {figures.slot_words(per['slot_s'])} slot of trip "
            f"{v['trip_id']}, with the slot's error.",
        ),
        "ecmf": figures.pems_ecmf(
            "pems-ecmf",
            [(s["slot_s"], s["errors"]) for s in v["slots"]],
            threshold=threshold,
            quantile=quantile,
            label="Empirical cumulative mass function of the slot errors for each slot length.",
        ),
        "rpm": figures.pems_rpm_bands(
            "pems-rpm",
            v["rpm_bands"],
            slot_s=rpm_slot,
            label="Share of the slots in each error class, by the slot's median engine speed.",
        )
        if v["rpm_bands"]
        else None,
    }


@router.get("/pems/{validation_id}")
def validation_page(
    validation_id: RowId, request: Request, login: PageLogin, session: SessionDep
) -> Response:
    principal = login.principal
    _staff(principal)
    row, trip = pems.get_validation(session, principal, validation_id)  # NotFound outside the fleet
    v = validation_view(row, trip)
    vehicle = session.get(Vehicle, trip.vehicle_id)
    others = [r for r in pems.list_validations(session, trip) if r.id != row.id]
    return render_page(
        request,
        "validation.html",
        login,
        title=f"PEMS validation {row.id}",
        mode="one",
        v=v,
        trip=trip,
        vehicle=vehicle,
        others=others,
        figs=validation_figures(v),
        slot_words=figures.slot_words,
        rpm_band_words=figures.rpm_band_words,
        error_class_words=figures.error_class_words,
    )


@router.get("/vehicles/{vehicle_id}/validation")
def vehicle_validation_page(
    vehicle_id: RowId, request: Request, login: PageLogin, session: SessionDep
) -> Response:
    principal = login.principal
    _staff(principal)
    vehicle = tenancy.get_vehicle(session, principal, vehicle_id)
    found = pems.vehicle_pems(session, principal, vehicle)
    pooled = [(p.trip, validation_view(p.validation, p.trip)) for p in found.trips]
    refused = [(r.trip, validation_view(r.validation, r.trip)) for r in found.refused]
    shown = {v["id"] for _, v in pooled + refused}
    earlier = [
        (trip, validation_view(row, trip))
        for trip, _ in pooled + refused
        for row in pems.list_validations(session, trip)
        if row.id not in shown
    ]
    verdict = found.verdict.to_dict()
    figs: dict[str, figures.Figure | None] = {"litres": None, "ecmf": None, "rpm": None}
    if pooled:
        views = [v for _, v in pooled]
        figs["litres"] = figures.pems_litres(
            "pems-litres",
            [f"trip {v['trip_id']}" for v in views],
            [v["obd_l"] for v in views],
            [v["pems_l"] for v in views],
            fc_diff=[v["fc_diff"] for v in views],
            x_title="Validated trip [id]",
            label=f"OBD against PEMS fuel over each validated trip of {vehicle.name}, with FC_diff.",
        )
        lengths = sorted({s["slot_s"] for v in views for s in v["slots"]})
        figs["ecmf"] = figures.pems_ecmf(
            "pems-ecmf",
            [
                (length, [e for v in views for s in v["slots"] if s["slot_s"] == length for e in s["errors"]])
                for length in lengths
            ],
            threshold=verdict["threshold"],
            quantile=verdict["quantile"],
            label="Empirical cumulative mass function of the slot errors of all validated trips, per slot length.",
        )
        bands = pooled_bands(views)
        if bands:
            figs["rpm"] = figures.pems_rpm_bands(
                "pems-rpm",
                bands,
                slot_s=views[0]["rpm_slot_s"] or 180.0,
                label="Share of the slots of all validated trips in each error class, by median engine speed.",
            )
    return render_page(
        request,
        "validation.html",
        login,
        title=f"PEMS validation · {vehicle.name}",
        mode="vehicle",
        vehicle=vehicle,
        found=found,
        verdict=verdict,
        pooled=pooled,
        refused=refused,
        earlier=earlier,
        default_fuel=pems.default_fuel(vehicle),
        figs=figs,
        slot_words=figures.slot_words,
        rpm_band_words=figures.rpm_band_words,
        error_class_words=figures.error_class_words,
    )
