"""``GET /fuel-models`` (the fleet's fuel model) and ``GET /fuel-models/{id}`` (one version), with the fit and
activate forms.

The page is ``GET /api/v1/fuel-models`` and ``GET /api/v1/fuel-models/{id}`` drawn: the active version's report
as the thesis's tables (the fit on the calibration drivers: fixed effects with SE, t, p, 95 % CI and standardised
betas, Tables 3–6/10; random-effect SDs and D, Tables 8/11; σ, δ; logLik, AIC, BIC; the likelihood-ratio tests
against the nested and thesis models, Tables 7/9; RMSE, MAPE and ERR_aggr of the calibration and control groups,
Tables 12–13), its diagnostics as figures (histogram of the marginal residuals, conditional residuals against the
fitted values, ECMF of ERR_inst and ERR_aggr per group: Figs. 18–21, from the arrays the fit job stored), and the
list of versions with their fit job's status. A fleet without an active fitted model is told so plainly, with the
thesis default (model 42, Tables 5 and 8) that scoring uses meanwhile. ``/fuel-models/{id}`` is any version,
bookmarkable; while its fit is queued or running the page reloads itself every few seconds (a ``<meta>``
refresh, no script).

Admins and managers get two forms (each with the session's CSRF token): fit a new version (``POST
/fuel-models``: the trips of a date range and vehicles, or chosen trips; the thesis model, method, share of
calibration drivers, seed; what ``POST /api/v1/fuel-models`` takes), answered with a redirect (303) to the new
version's page, or the page again with what is wrong; and activate a fitted version (``POST
/fuel-models/{id}/activate``, optionally queueing the fleet's trips for re-scoring, as ``POST
/api/v1/fuel-models/{id}/activate?rescore=true``). Viewers see everything but the forms (403 if they post);
drivers get 403, as from the API.
"""

from __future__ import annotations

import math
import re
from datetime import UTC, date, datetime, time, timedelta
from typing import Annotated, Any

from fastapi import APIRouter, Form, Request
from fastapi.responses import RedirectResponse, Response

from app.api.deps import ExecutorDep, RowId, SessionDep
from app.engine import fuel_models as engine_fuel_models
from app.engine import lmm
from app.engine.lmm.formula import INTERCEPT
from app.errors import AppError, Forbidden
from app.frontend import figures
from app.frontend.dashboard import choices, render_page
from app.frontend.shell import MANAGERS, STAFF, PageLogin
from app.services import fuel_model_fits, reports, trips
from app.services.fuel_model_fits import FitRequest, VersionView
from app.services.sessions import BrowserLogin

router = APIRouter(include_in_schema=False)

#: the thesis models the fit form offers (app.engine.lmm.MODELS), the default first
MODEL_CHOICES = (
    ("42", "42: v2, acc, GasPedal (default)"),
    ("46", "46: 42 with varPower(fitted)"),
    ("41", "41: 42 with IntakeAir"),
    ("43", "43: GasPedal only (Lee et al.)"),
    ("40", "40: intercept only (null)"),
)
TRIP_CHOICES = 500
REFRESH_S = 5
#: unit of each fuel-model dataset column (app.engine.signals.build_fuel_dataset)
UNITS = {
    "FM": "mg/injection",
    "v2": "(m/s)²/100",
    "acc": "m/s²",
    "GasPedal": "%",
    "IntakeAir": "mg/cycle",
    "RPM": "1/min",
    "speed_kmh": "km/h",
    "fc_lps": "l/s",
    "fc_l_per_km": "l/km",
}
ERR_INST_LIMIT, ERR_AGGR_LIMIT = 0.30, 0.08  # the thesis's yardsticks (Figs. 20–21)


# --- formatting --------------------------------------------------------------------------------------------


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def sig(value: Any, digits: int = 4) -> str:
    """A number with ``digits`` significant digits (``7.065``, ``1193``, ``5.18e-08``), or an en dash."""
    if not _finite(value):
        return "–"
    v = float(value)
    if v == 0.0:
        return "0"
    magnitude = math.floor(math.log10(abs(v)))
    if magnitude >= 6 or magnitude < -4:
        return f"{v:.{digits - 1}e}"
    return f"{v:,.{max(0, digits - 1 - magnitude)}f}"


def p_value(value: Any) -> str:
    """A p-value as R prints it in summaries: ``< 0.0001`` for tiny ones, else four decimals."""
    if not _finite(value):
        return "–"
    return "< 0.0001" if value < 1e-4 else f"{value:.4f}"


def share(value: Any, digits: int = 1) -> str:
    """A share [-] in % (``12.3 %``), or an en dash."""
    return "–" if not _finite(value) else f"{100.0 * value:.{digits}f} %"


def per_unit(term: str, response: str) -> str:
    """The unit of a fixed effect or random-effect SD: the response's per the term's."""
    out = UNITS.get(response, "")
    if term == INTERCEPT or not out:
        return out
    return f"{out} per {UNITS[term]}" if term in UNITS else out


# --- the page --------------------------------------------------------------------------------------------


def _require_staff(login: BrowserLogin) -> None:
    if not login.principal.has_role(*STAFF):
        raise Forbidden(
            "Driver users do not see the fleet's fuel models (a report holds every driver's data); your own "
            "effects are on your driver page."
        )


def _label(view: VersionView) -> str:
    if view.builtin:
        return "thesis default (model 42)"
    model = (view.request or {}).get("model")
    return f"model {model}" if model else "own formula"


def default_model() -> dict[str, Any]:
    """The thesis default scoring uses without a fitted model: model 42's Table 5 fixed effects, Table 8's D, σ."""
    m = engine_fuel_models.thesis_default_model()
    sds = [math.sqrt(m.random_cov[j][j]) for j in range(len(m.random_terms))]
    return {
        "label": m.label,
        "formula": lmm.MODELS["42"].formula,
        "response": m.response,
        "fixed": [
            {"symbol": f"β{j}", "term": t, "estimate": b}
            for j, (t, b) in enumerate(zip(m.fixed_terms, m.beta, strict=True))
        ],
        "random": [
            {"symbol": f"√d{j + 1}{j + 1}", "term": t, "sd": sd, "variance": sd**2}
            for j, (t, sd) in enumerate(zip(m.random_terms, sds, strict=True))
        ],
        "sigma": m.sigma,
    }


def _diagnostics(report: dict[str, Any]) -> dict[str, figures.Figure | None]:
    d = report.get("diagnostics") or {}
    unit = UNITS.get(report["fit"].get("response"), "response unit")
    ecmf = d.get("ecmf") or {}
    aggr = ecmf.get("err_aggr") or {}
    aggr_max = max(
        [ERR_AGGR_LIMIT * 2.5] + [v for g in aggr.values() for v in (g or {}).get("x") or () if _finite(v)]
    )
    return {
        "histogram": figures.residual_histogram(
            "residual-histogram",
            d.get("residual_histogram") or {},
            unit=unit,
            label="Histogram of the marginal residuals of the calibration rows (thesis Fig. 18).",
        ),
        "scatter": figures.residuals_vs_fitted(
            "residuals-fitted",
            d.get("residuals_vs_fitted") or {},
            unit=unit,
            label="Conditional residuals against the conditional fitted values, a sample of the calibration "
            "rows (thesis Fig. 19).",
        ),
        "err_inst": figures.error_ecmf(
            "ecmf-err-inst",
            ecmf.get("err_inst") or {},
            x_title="ERR_inst, error of one second [%]",
            threshold=ERR_INST_LIMIT,
            x_max=1.0,
            label="Cumulative share of the rows by their instantaneous error, calibration and control drivers "
            "(thesis Fig. 20).",
        ),
        "err_aggr": figures.error_ecmf(
            "ecmf-err-aggr",
            aggr,
            x_title="ERR_aggr, error of a driver's litres [%]",
            threshold=ERR_AGGR_LIMIT,
            x_max=1.05 * aggr_max,
            markers=True,
            label="Cumulative share of the drivers by the error of their aggregated litres, calibration and "
            "control drivers (thesis Fig. 21).",
        ),
    }


def _trip_options(session, login: BrowserLogin) -> list[tuple[int, str]]:
    rows, _ = trips.list_trips(session, login.principal, limit=TRIP_CHOICES, offset=0)
    names = reports.driver_names(session, sorted({t.driver_id for t in rows if t.driver_id is not None}))
    out = []
    for t in rows:
        start = t.started_at or t.created_at
        who = names.get(t.driver_id, "no driver") if t.driver_id is not None else "no driver"
        out.append((t.id, f"Trip {t.id} · {start:%Y-%m-%d %H:%M} · {who} · {t.filename}"))
    return out


def _page(
    request: Request,
    login: BrowserLogin,
    session,
    shown: VersionView | None,
    *,
    index: bool,
    form: dict[str, Any] | None = None,
    form_error: str | None = None,
    status_code: int = 200,
    activated: int | None = None,
) -> Response:
    views = fuel_model_fits.list_versions(session, login.principal)
    active = next((v for v in views if v.row.active and not v.builtin), None)
    report = shown.report if shown is not None else None
    pending = shown is not None and shown.status in ("queued", "running")
    can_change = login.principal.has_role(*MANAGERS)
    names: dict[int, str] = {}
    if report is not None:
        ids = report["split"]["calibration"]["driver_ids"] + report["split"]["control"]["driver_ids"]
        names = reports.driver_names(session, sorted(ids))
    if shown is None:
        title = "Fuel models"
    else:
        title = f"Fuel model version {shown.row.version}"
    return render_page(
        request,
        "fuel_models.html",
        login,
        status_code=status_code,
        title=title,
        index=index,
        views=views,
        active=active,
        shown=shown,
        report=report,
        figs=_diagnostics(report) if report is not None else {},
        default=default_model(),
        pending=pending,
        refresh_s=REFRESH_S,
        can_change=can_change,
        names=names,
        label_of=_label,
        sig=sig,
        p_value=p_value,
        share=share,
        per_unit=per_unit,
        units=UNITS,
        err_limits={"inst": ERR_INST_LIMIT, "aggr": ERR_AGGR_LIMIT},
        model_choices=MODEL_CHOICES,
        trip_options=_trip_options(session, login) if can_change else [],
        options=choices(session, login.principal) if can_change else None,
        form=form or {},
        form_error=form_error,
        activated=activated if shown is not None and shown.row.active else None,
    )


@router.get("/fuel-models")
def fuel_models_page(request: Request, login: PageLogin, session: SessionDep) -> Response:
    _require_staff(login)
    views = fuel_model_fits.list_versions(session, login.principal)
    active = next((v for v in views if v.row.active and not v.builtin), None)
    return _page(request, login, session, active, index=True)


@router.get("/fuel-models/{version_id}")
def fuel_model_page(version_id: RowId, request: Request, login: PageLogin, session: SessionDep) -> Response:
    _require_staff(login)
    view = fuel_model_fits.get_version(session, login.principal, version_id)  # NotFound for another fleet's
    raw = request.query_params.get("activated", "")
    activated = int(raw) if raw.isdigit() else None
    return _page(request, login, session, view, index=False, activated=activated)


# --- the forms -------------------------------------------------------------------------------------------


class FormProblem(ValueError):
    """A fit form value that does not parse; the message names the field."""


def _day(raw: str | None, name: str) -> date | None:
    raw = (raw or "").strip()
    if not raw:
        return None
    try:
        return date.fromisoformat(raw)
    except ValueError:
        raise FormProblem(f"'{raw}' is not a date (YYYY-MM-DD): the {name} field.") from None


def _ids(values: list[str], name: str) -> tuple[int, ...]:
    out = []
    for value in values:
        for part in re.split(r"[\s,;]+", value.strip()):
            if not part:
                continue
            if not part.isdigit():
                raise FormProblem(f"'{part}' is not an id: the {name} field.")
            out.append(int(part))
    return tuple(out)


def _number(raw: str | None, name: str, kind: type, default: Any) -> Any:
    raw = (raw or "").strip()
    if not raw:
        return default
    try:
        return kind(raw)
    except ValueError:
        raise FormProblem(f"'{raw}' is not a number: the {name} field.") from None


def fit_request_from_form(form: dict[str, Any]) -> FitRequest:
    """The fit the form asks for: ``choose`` "range" (``from``/``to`` calendar dates in UTC, ``to`` included,
    and ``vehicle_ids``) or "trips" (``trip_ids``); ``model``, ``method``, ``calibration_share`` [-], ``seed``."""
    model = form.get("model") or "42"
    method = form.get("method") or "REML"
    calibration_share = _number(form.get("calibration_share"), "calibration share", float, 0.5)
    seed = _number(form.get("seed"), "seed", int, 0)
    common = {"model": model, "method": method, "calibration_share": calibration_share, "seed": seed}
    if form.get("choose") == "trips":
        trip_ids = _ids(form.get("trip_ids") or [], "trips")
        if not trip_ids:
            raise FormProblem("Choose at least one trip, or fit on a date range.")
        return FitRequest(trip_ids=trip_ids, **common)
    day_from, day_to = _day(form.get("from"), "from"), _day(form.get("to"), "to")
    if day_from and day_to and day_to < day_from:
        raise FormProblem("The end date is before the start date: no trip can match.")
    vehicle_ids = _ids(form.get("vehicle_ids") or [], "vehicles")
    return FitRequest(
        date_from=datetime.combine(day_from, time(0), tzinfo=UTC) if day_from else None,
        date_to=datetime.combine(day_to + timedelta(days=1), time(0), tzinfo=UTC) if day_to else None,
        vehicle_ids=vehicle_ids or None,
        **common,
    )


def _require_manager(login: BrowserLogin) -> None:
    if not login.principal.has_role(*MANAGERS):
        raise Forbidden("Only admins and managers fit and activate fuel models.")


@router.post("/fuel-models")
async def fit_version(
    request: Request, login: PageLogin, session: SessionDep, executor: ExecutorDep
) -> Response:
    _require_manager(login)
    raw = await request.form()
    form = {
        "choose": raw.get("choose") or "range",
        "from": raw.get("from"),
        "to": raw.get("to"),
        "vehicle_ids": [str(v) for v in raw.getlist("vehicle_ids")],
        "trip_ids": [str(v) for v in raw.getlist("trip_ids")],
        "model": raw.get("model"),
        "method": raw.get("method"),
        "calibration_share": raw.get("calibration_share"),
        "seed": raw.get("seed"),
    }
    try:
        fit = fit_request_from_form(form)
        row, _job = fuel_model_fits.request_fit(session, login.principal, fit, dispatch=executor.submit)
    except (FormProblem, AppError) as exc:
        session.rollback()  # nothing half-stored
        status = exc.status if isinstance(exc, AppError) else 422
        detail = exc.detail if isinstance(exc, AppError) else str(exc)
        views = fuel_model_fits.list_versions(session, login.principal)
        active = next((v for v in views if v.row.active and not v.builtin), None)
        return _page(
            request, login, session, active, index=True, form=form, form_error=detail, status_code=status
        )
    return RedirectResponse(f"/fuel-models/{row.id}", status_code=303)


@router.post("/fuel-models/{version_id}/activate")
def activate(
    version_id: RowId,
    login: PageLogin,
    session: SessionDep,
    executor: ExecutorDep,
    rescore: Annotated[str | None, Form()] = None,
) -> Response:
    _require_manager(login)
    view, jobs = fuel_model_fits.activate_version(
        session, login.principal, version_id, rescore=bool(rescore), dispatch=executor.submit
    )
    return RedirectResponse(f"/fuel-models/{view.row.id}?activated={len(jobs)}", status_code=303)
