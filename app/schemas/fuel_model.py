"""Fuel-model versions: the fit request, the version list, the full report (thesis Tables 3–13) and activation."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

ThesisModel = Literal["40", "41", "42", "43", "46"]
FitMethod = Literal["REML", "ML"]
JobStatus = Literal["queued", "running", "done", "failed"]


class FuelModelFitCreate(BaseModel):
    """Fit a fleet fuel model from chosen trips (a job: the answer is 202 with the version and its job)."""

    model_config = ConfigDict(populate_by_name=True, extra="forbid")

    trip_ids: list[int] | None = Field(
        None,
        min_length=1,
        max_length=10_000,
        description="Trips of the fleet to fit on; omit to choose by `from`, `to` and `vehicle_ids` "
        "(all the fleet's trips when none of them is given). Not together with the filters.",
    )
    date_from: datetime | None = Field(
        None,
        alias="from",
        description="Trips starting at or after this time (ISO 8601 with a UTC offset; the upload time when the "
        "start is unknown).",
    )
    date_to: datetime | None = Field(
        None, alias="to", description="Trips starting before this time (ISO 8601 with a UTC offset)."
    )
    vehicle_ids: list[int] | None = Field(
        None, min_length=1, description="Only trips of these vehicles (ids of another fleet match nothing)."
    )
    model: ThesisModel | None = Field(
        None,
        description="A thesis model: 40 null, 41 with IntakeAir, 42 reduced (default), 43 Lee et al., 46 = 42 "
        "with varPower of the fitted values. Not together with `formula`.",
    )
    formula: str | None = Field(
        None,
        max_length=500,
        description="A formula in the thesis (lme4) notation over the fuel-model dataset's columns (FM, v2, acc, "
        "GasPedal, IntakeAir, RPM, speed_kmh, fc_lps, fc_l_per_km), grouped by driver, e.g. "
        "`FM ~ 1 + v2 + acc + GasPedal + (1 + acc + GasPedal || driver)`.",
    )
    method: FitMethod = Field(
        "REML", description="Estimation method of the reported fit (LRTs always use ML)."
    )
    variance: str | None = Field(
        None,
        max_length=100,
        description="Residual variance function: `power` (varPower of the fitted values, eq. 47), "
        "`power:COLUMN` (of a column), `none`; omitted: the thesis model's own (none for a formula).",
    )
    calibration_share: float = Field(
        0.5, gt=0.0, lt=1.0, description="Share of the drivers in the calibration group [-] (thesis: half)."
    )
    seed: int = Field(0, ge=0, le=2**32 - 1, description="Seed of the random split of drivers.")

    @field_validator("date_from", "date_to")
    @classmethod
    def _aware(cls, value: datetime | None) -> datetime | None:
        if value is not None and value.tzinfo is None:
            raise ValueError("needs a UTC offset (e.g. 2026-03-01T00:00:00Z)")
        return value


class FuelModelFitAccepted(BaseModel):
    """The new version and its fit job (follow it at GET /api/v1/fuel-models/{id})."""

    id: int = Field(description="Fuel-model version id.")
    version: int = Field(description="Version number within the fleet (1, 2, …; 0 is the built-in default).")
    status: JobStatus = Field(description="Status of the fit job: queued right after the request.")
    job_id: int = Field(description="Id of the fit job.")


class FuelModelRead(BaseModel):
    """One stored fuel-model version of the fleet."""

    id: int = Field(description="Fuel-model version id.")
    version: int = Field(
        description="Version number within the fleet; 0 is the built-in thesis default (model 42)."
    )
    formula: str = Field(description="Model formula in the thesis notation.")
    method: str = Field(
        description="REML or ML; `thesis-default` for the built-in row, `fixed` for a linear model."
    )
    variance: str | None = Field(
        description="Residual variance function: power, power:COLUMN, or null (none)."
    )
    builtin: bool = Field(description="True for the built-in thesis default (version 0).")
    fitted: bool = Field(
        description="True when the version holds a model scoring can use (false while its fit is "
        "queued or running, or after it failed)."
    )
    status: JobStatus | None = Field(
        description="Status of its fit job: queued, running, done or failed; null for a version made without one "
        "(the built-in default, or parameters stored directly)."
    )
    job_id: int | None = Field(description="Id of its fit job, if any.")
    error: str | None = Field(description="Why the fit failed, in plain words (status failed).")
    created_at: datetime = Field(description="When the version was asked for (UTC).")
    active: bool = Field(description="True for the one version the fleet's trips are scored with.")
    activated_at: datetime | None = Field(description="When the version last became the active one (UTC).")
    n_drivers: int | None = Field(description="Drivers with fuel-model rows (calibration and control).")
    n_rows: int | None = Field(
        description="Fuel-model rows (1 Hz seconds) of the chosen trips after the filter rules."
    )
    n_trips: int | None = Field(description="Trips that gave fuel-model rows.")


class FuelModelList(BaseModel):
    items: list[FuelModelRead] = Field(description="The fleet's versions, newest first.")
    total: int = Field(description="Number of versions.")


class FitRequestRead(BaseModel):
    """What the fit was asked for, with the chosen trips frozen."""

    model_config = ConfigDict(populate_by_name=True)

    trip_ids: list[int] = Field(description="The trips chosen when the fit was asked for.")
    date_from: str | None = Field(None, alias="from", description="The `from` filter, if given (ISO 8601).")
    date_to: str | None = Field(None, alias="to", description="The `to` filter, if given (ISO 8601).")
    vehicle_ids: list[int] | None = Field(None, description="The vehicle filter, if given.")
    model: str | None = Field(None, description="The thesis model asked for, if any.")
    formula: str = Field(description="The formula fitted.")
    method: str = Field(description="REML or ML.")
    variance: str | None = Field(None, description="power, power:COLUMN or null.")
    calibration_share: float = Field(description="Share of drivers in the calibration group [-].")
    seed: int = Field(description="Seed of the split.")


class SkippedTrip(BaseModel):
    trip_id: int = Field(description="A chosen trip that gave no fuel-model rows.")
    reason: str = Field(description="Why, in plain words.")


class FitData(BaseModel):
    """Where the rows came from."""

    trips_used: list[int] = Field(description="Trips that gave fuel-model rows.")
    trips_skipped: list[SkippedTrip] = Field(description="Trips left out, with the reason.")
    rows_in: int = Field(description="Seconds of the used trips' 1 Hz grids before the filter rules.")
    rows_removed: dict[str, int] = Field(
        description="Rows removed by each refinement rule (missing, speed_min, fm_min, fc_max; thesis §3.3)."
    )
    n_rows: int = Field(description="Rows kept.")
    n_drivers: int = Field(description="Drivers with rows.")


class SplitGroup(BaseModel):
    driver_ids: list[int] = Field(description="Drivers of the group.")
    n_rows: int = Field(description="Their rows.")


class FitSplit(BaseModel):
    """The calibration/control split of drivers."""

    rule: str = Field(description="The split rule in words.")
    seed: int = Field(description="Seed of the split.")
    calibration_share: float = Field(description="Share of drivers asked for the calibration group [-].")
    calibration: SplitGroup = Field(description="Drivers the model is fitted on.")
    control: SplitGroup = Field(description="Drivers it is validated on (population prediction, no BLUP).")


class FixedEffectRow(BaseModel):
    term: str = Field(description="Fixed-effect term, `(Intercept)` or a column.")
    symbol: str = Field(description="The thesis's symbol β0, β1, …")
    estimate: float | None = Field(description="Estimate [response unit per regressor unit].")
    se: float | None = Field(description="Standard error.")
    df: int = Field(description="Denominator degrees of freedom (nlme's rule for one grouping level).")
    t: float | None = Field(description="t value = estimate / SE.")
    p: float | None = Field(description="Two-sided p-value of t with df degrees of freedom.")
    ci_low: float | None = Field(description="Lower end of the 95 % interval, estimate − t(0.975, df)·SE.")
    ci_high: float | None = Field(description="Upper end of the 95 % interval.")
    standardized_beta: float | None = Field(
        description="β·sd(x)/sd(y) (thesis Tables 4/6); null for the intercept."
    )


class RandomEffectRow(BaseModel):
    term: str = Field(description="Random-effect term (by driver).")
    symbol: str = Field(description="The thesis's symbol √d11, √d22, …")
    sd: float | None = Field(description="SD of the effect across drivers.")
    ci_low: float | None = Field(
        description="Lower end of its approximate 95 % interval (0 at the boundary)."
    )
    ci_high: float | None = Field(description="Upper end (null when not estimable).")
    variance: float | None = Field(description="SD² (the diagonal of D, thesis Tables 8/11).")


class Estimate(BaseModel):
    estimate: float | None = Field(description="Point estimate.")
    ci_low: float | None = Field(description="Lower end of the approximate 95 % interval.")
    ci_high: float | None = Field(description="Upper end of the approximate 95 % interval.")


class FitTable(BaseModel):
    """The fit as the thesis's Tables 3/5/10 (with 4/6 standardised betas and 8/11 the matrix D)."""

    formula: str = Field(description="Formula fitted.")
    method: str = Field(description="REML or ML.")
    variance: str | None = Field(description="Variance function as nlme prints it, or null.")
    response: str = Field(description="Response column.")
    group: str = Field(description="Grouping column (driver).")
    n_obs: int = Field(description="Calibration rows.")
    n_groups: int = Field(description="Calibration drivers.")
    loglik: float | None = Field(description="Log-likelihood (REML or ML, as fitted).")
    aic: float | None = Field(description="Akaike's information criterion.")
    bic: float | None = Field(description="Bayesian information criterion.")
    df: int = Field(description="Number of estimated parameters.")
    fixed_effects: list[FixedEffectRow] = Field(description="Fixed effects with SE, t, p and 95 % CI.")
    random_effects: list[RandomEffectRow] = Field(description="Random-effect SDs with their 95 % CI.")
    random_cov: list[list[float | None]] = Field(description="Covariance matrix D of the random effects.")
    random_cor: list[list[float | None]] = Field(description="Correlation matrix of the random effects.")
    sigma: Estimate = Field(description="Residual scale σ with its 95 % CI.")
    sigma2: float | None = Field(description="σ² (R_i = σ² I for a homoscedastic fit).")
    delta: Estimate | None = Field(description="varPower exponent δ with its 95 % CI; null without varPower.")
    converged: bool = Field(description="Whether the optimiser converged.")
    message: str = Field(description="The optimiser's message.")
    nit: int = Field(description="Optimiser iterations.")
    warnings: list[str] = Field(description="Things to know (boundary estimates, non-convergence).")
    seconds: float | None = Field(description="Time of the fit [s].")


class LrtSide(BaseModel):
    label: str = Field(description="Model label (e.g. model 43, without v2, requested model).")
    formula: str = Field(description="Its formula.")
    variance: str | None = Field(description="Its variance function, or null.")
    df: int | None = Field(description="Its number of parameters.")
    aic: float | None = Field(description="AIC of its ML fit.")
    bic: float | None = Field(description="BIC of its ML fit.")
    loglik: float | None = Field(description="Log-likelihood of its ML fit.")
    converged: bool | None = Field(description="Whether its fit converged; null when it failed.")


class LrtRow(BaseModel):
    """A likelihood-ratio test of nested ML fits on the calibration rows (thesis Tables 7, 9)."""

    label: str = Field(description="`small vs big`.")
    small: LrtSide = Field(description="The nested (smaller) model.")
    big: LrtSide = Field(description="The larger model.")
    l_ratio: float | None = Field(description="L.Ratio = 2(logLik_big − logLik_small).")
    df_diff: int | None = Field(description="Degrees of freedom of the χ² test (df_big − df_small).")
    p_value: float | None = Field(description="P(χ²(df_diff) > L.Ratio).")
    note: str = Field(description="A caveat, e.g. for variance components on the boundary.")
    error: str | None = Field(description="Why the test could not be made, if so.")


class IccRead(BaseModel):
    """ICC of the null model FM ~ 1 + (1 | driver) on the calibration rows (DESIGN.md errata)."""

    formula: str | None = Field(description="The null model.")
    method: str = Field(description="REML.")
    intercept_sd: float | None = Field(None, description="SD of the drivers' intercepts σ_b.")
    sigma: float | None = Field(None, description="Residual SD σ.")
    icc: float | None = Field(None, description="Between-driver share σ_b² / (σ_b² + σ²) [-].")
    n_obs: int | None = Field(None, description="Rows.")
    n_groups: int | None = Field(None, description="Drivers.")
    error: str | None = Field(description="Why the null model could not be fitted, if so.")


class DriverAggregateError(BaseModel):
    driver_id: int = Field(description="Driver.")
    err_aggr: float | None = Field(description="ERR_aggr = |C − Ĉ|/|C| of the driver's litres (eq. 51) [-].")


class GroupMetrics(BaseModel):
    """Validation metrics of one group (thesis Tables 12–13)."""

    n_rows: int = Field(description="Rows of the group.")
    n_drivers: int = Field(description="Drivers of the group.")
    rmse: float | None = Field(description="RMSE of FM (eq. 49) [mg/injection].")
    mape: float | None = Field(description="MAPE of FM (eq. 50) [-].")
    rmse_aggr: float | None = Field(description="RMSE of the drivers' aggregated litres (Table 13) [l].")
    mape_aggr: float | None = Field(description="Mean ERR_aggr over the drivers (Table 13) [-].")
    n_zero: int = Field(description="Rows left out of ERR_inst and MAPE because FM = 0.")
    err_inst_p50: float | None = Field(description="Median ERR_inst (eq. 48) [-].")
    err_inst_p80: float | None = Field(description="80th percentile of ERR_inst [-].")
    err_inst_p90: float | None = Field(description="90th percentile of ERR_inst [-].")
    share_err_inst_below_30pct: float | None = Field(
        description="Share of rows with ERR_inst < 0.30 (thesis: more than 80 %)."
    )
    share_err_aggr_below_8pct: float | None = Field(
        description="Share of drivers with ERR_aggr < 0.08 (thesis: more than 85 %)."
    )
    err_aggr: list[DriverAggregateError] = Field(description="ERR_aggr per driver.")


class FitValidation(BaseModel):
    calibration: GroupMetrics = Field(description="Calibration drivers, predicted with their BLUPs.")
    control: GroupMetrics = Field(description="Control drivers, predicted with the population model.")


class Histogram(BaseModel):
    residuals: str = Field(description="Which residuals: marginal, y − Xβ̂ (eq. 45; thesis Fig. 18).")
    edges: list[float] = Field(description="Bin edges (one more than counts) [mg/injection].")
    counts: list[int] = Field(description="Rows per bin.")
    n: int = Field(description="Rows.")


class ResidualScatter(BaseModel):
    residuals: str = Field(description="Which residuals: conditional, y − Xβ̂ − Zb̂ (eq. 44; thesis Fig. 19).")
    fitted: list[float] = Field(description="Conditional fitted values Xβ̂ + Zb̂ of a seeded sample of rows.")
    residual: list[float] = Field(description="Their conditional residuals.")
    n_total: int = Field(description="Calibration rows the sample (at most 2000) is drawn from.")


class Ecmf(BaseModel):
    x: list[float] = Field(description="Sorted values at evenly spaced ranks (at most 201).")
    p: list[float] = Field(description="ECMF at x: share of values ≤ x.")
    n: int = Field(description="Number of values.")


class GroupEcmf(BaseModel):
    calibration: Ecmf = Field(description="Calibration group.")
    control: Ecmf = Field(description="Control group.")


class EcmfPair(BaseModel):
    err_inst: GroupEcmf = Field(description="ECMF of ERR_inst per row (thesis Fig. 20).")
    err_aggr: GroupEcmf = Field(description="ECMF of ERR_aggr per driver (thesis Fig. 21).")


class Diagnostics(BaseModel):
    """Arrays for the fuel-model page's plots."""

    residual_histogram: Histogram = Field(description="Histogram of the marginal residuals.")
    residuals_vs_fitted: ResidualScatter = Field(description="Conditional residuals against fitted values.")
    ecmf: EcmfPair = Field(description="Empirical cumulative mass functions of the errors per group.")


class FuelModelReport(BaseModel):
    """The full report of a fitted version (thesis Tables 3–13, Figs. 18–21)."""

    data: FitData = Field(description="The trips and rows behind the fit.")
    split: FitSplit = Field(description="Calibration and control drivers.")
    fit: FitTable = Field(description="The fit on the calibration rows.")
    lrt: list[LrtRow] = Field(description="Likelihood-ratio tests against the nested models (ML).")
    icc: IccRead = Field(description="ICC of the null model.")
    validation: FitValidation = Field(description="RMSE, MAPE, ERR_inst and ERR_aggr per group.")
    diagnostics: Diagnostics = Field(description="Plot data.")
    seconds: float | None = Field(description="Time the fit job took [s].")


class FuelModelDetail(FuelModelRead):
    """A version with what was asked for and, once fitted, its full report."""

    request: FitRequestRead | None = Field(
        description="The fit request; null for versions made without a job."
    )
    report: FuelModelReport | None = Field(description="The full report; null until the fit is done.")


class FuelModelActivated(FuelModelRead):
    """The version now active."""

    rescore_jobs: int = Field(description="Trips queued for re-scoring with it (0 without rescore=true).")
