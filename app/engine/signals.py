"""Signal preprocessing for the fuel model (thesis §3.2–3.3).

Fuel metering and fuel rate (eq. 34)::

    FC_inst [l/s] = cylinders · RPM · FM / (2 · 1000 · 60 · ρ_fuel)

with FM the fuel injected per cylinder per injection [mg] (one injection per cylinder every two crank
revolutions of a four-stroke engine), RPM [1/min] and ρ_fuel [g/l] (825 for the thesis's diesel). The
inverse gives FM from a fuel rate (OBD PID 0x5E, l/h).

Litres per kilometre, the dimensionally correct form of eq. 39 (the thesis prints ``FC_inst/(3600·speed)``;
DESIGN.md errata)::

    FC_km [l/km] = 3600 · FC_inst [l/s] / speed [km/h]

Intake air from a mass-air-flow sensor (OBD PID 0x10, g/s), on the same per-cylinder, per-engine-cycle
basis as FM (thesis: "milligrams of air flowing inside the combustion chamber for each injection cycle")::

    IntakeAir [mg/cycle] = MAF [g/s] · 1000 / (cylinders · RPM / 120)
                         = MAF · 1000 · 120 / (RPM · cylinders)

(``RPM/120`` is the number of four-stroke cycles per second of each cylinder.)

Fuel-model dataset (thesis §3.3, :func:`build_fuel_dataset`):

1. *1 Hz resampling.* The grid is the whole seconds ``t_k`` from the first whose window lies inside the
   trace to the last the trace reaches. Row ``k`` summarises
   the window ``(t_k − 1 s, t_k]``: acceleration is the mean of the samples in the window (at 10 Hz
   exactly "the average of the last ten values" of the thesis; at 2–5 Hz the last 2–5); every other
   signal takes the last valid sample in the window (sample-and-hold). A second with no sample is a
   missing row.
2. *Fuel-metering smoothing.* A centred 5 s moving average of FM on the 1 Hz grid (``t_k − 2 … t_k + 2``),
   all five seconds required. Centred, not trailing, because the dataset is offline and a trailing
   average would delay FM by 2 s against its regressors (acceleration, pedal), biasing the fit.
   ``FilterRules.fm_centred=False`` selects the trailing window ``t_k − 4 … t_k`` for live use.
3. *Refinement rules* applied in this order, each counting the rows it removes among those reaching
   it: ``missing`` (a required value is NaN: FM after smoothing, speed, acceleration, pedal, RPM and,
   when available, IntakeAir), ``speed_min`` (speed < 10 km/h, the stop-and-go regime), ``fm_min``
   (FM < 8.62 mg), ``fc_max`` (FC_km > 0.12 l/km, from the smoothed FM by eq. 34). The thesis lists the FM, FC and speed rules in
   the order FM, FC, speed; speed comes first here so that FC_km is only evaluated where it is finite
   and the ``fc_max`` count reports implausible fuel readings rather than near-standstill rows.

Acceleration comes from the IMU column ``acc_mps2`` when present; otherwise (and for IMU samples that
are NaN) it is derived from speed with the follower-only Kalman/RTS smoother of :mod:`app.engine.kalman`
(constant-acceleration model), so that it is consistent with the speed profile; the smoother restarts at each
recording segment (:mod:`app.engine.segments`), so no acceleration is derived across a pause.

Per-sample design frame for simulated or observed driving (:func:`design_frame`) uses the thesis's
variable names: ``v2 = speed_mps² / 100`` [(m/s)²/100], ``acc`` [m/s²], ``GasPedal`` [%], ``RPM``
[1/min], ``IntakeAir`` [mg/cycle], ``speed_kmh``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from app.engine.kalman import smooth_kinematics
from app.engine.segments import segments_of

__all__ = [
    "DATASET_COLUMNS",
    "RULE_ORDER",
    "FilterRules",
    "FuelDataset",
    "build_fuel_dataset",
    "design_frame",
    "fc_l_per_km",
    "fm_from_fuel_rate_lps",
    "fuel_rate_lps_from_fm",
    "intake_air_mg_from_maf",
    "resample_1hz",
    "smooth_fm",
]

#: Columns of a fuel-model dataset, in order (IntakeAir only when the trace has a source for it).
DATASET_COLUMNS = (
    "t_s",
    "FM",
    "v2",
    "acc",
    "GasPedal",
    "IntakeAir",
    "RPM",
    "speed_kmh",
    "fc_lps",
    "fc_l_per_km",
    "driver",
)

_MS_TO_KMH = 3.6
_GRID_EPS_S = 1e-9


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return value


def _cycles_per_second(rpm_rpm, cylinders: float) -> np.ndarray:
    """Injections (intake strokes) per second of the whole engine: cylinders·RPM/120; NaN when RPM ≤ 0."""
    rpm = np.asarray(rpm_rpm, dtype=float)
    rate = cylinders * rpm / 120.0
    return np.where(rpm > 0.0, rate, np.nan)


def fuel_rate_lps_from_fm(fm_mg, rpm_rpm, cylinders: int, fuel_density_g_per_l: float) -> np.ndarray:
    """Fuel rate from fuel metering, eq. 34.

    Parameters
    ----------
    fm_mg : array_like
        Fuel metering, fuel injected per cylinder per injection [mg].
    rpm_rpm : array_like
        Engine speed [1/min].
    cylinders : int
        Number of cylinders [-].
    fuel_density_g_per_l : float
        Fuel density [g/l] (diesel 825 in the thesis).

    Returns
    -------
    numpy.ndarray
        ``cylinders·rpm·fm / (2·1000·60·density)`` [l/s].
    """
    cyl = _positive("cylinders", cylinders)
    rho = _positive("fuel_density_g_per_l", fuel_density_g_per_l)
    fm = np.asarray(fm_mg, dtype=float)
    rpm = np.asarray(rpm_rpm, dtype=float)
    return cyl * rpm * fm / (2.0 * 1000.0 * 60.0 * rho)


def fm_from_fuel_rate_lps(fuel_rate_lps, rpm_rpm, cylinders: int, fuel_density_g_per_l: float) -> np.ndarray:
    """Fuel metering from a fuel rate, the inverse of eq. 34.

    Parameters
    ----------
    fuel_rate_lps : array_like
        Fuel rate [l/s] (OBD PID 0x5E gives l/h: divide by 3600 first).
    rpm_rpm : array_like
        Engine speed [1/min]; where it is ≤ 0 (engine off) the result is NaN.
    cylinders : int
        Number of cylinders [-].
    fuel_density_g_per_l : float
        Fuel density [g/l].

    Returns
    -------
    numpy.ndarray
        Fuel injected per cylinder per injection [mg].
    """
    cyl = _positive("cylinders", cylinders)
    rho = _positive("fuel_density_g_per_l", fuel_density_g_per_l)
    fc = np.asarray(fuel_rate_lps, dtype=float)
    rpm = np.asarray(rpm_rpm, dtype=float)
    safe_rpm = np.where(rpm > 0.0, rpm, 1.0)
    return np.where(rpm > 0.0, fc * 2.0 * 1000.0 * 60.0 * rho / (cyl * safe_rpm), np.nan)


def fc_l_per_km(fc_lps, speed_kmh) -> np.ndarray:
    """Fuel consumption per distance, ``3600·FC_inst/speed`` (eq. 39, DESIGN.md erratum).

    Parameters
    ----------
    fc_lps : array_like
        Instantaneous fuel rate [l/s].
    speed_kmh : array_like
        Vehicle speed [km/h]; where it is ≤ 0 the result is NaN (litres per km undefined at standstill).

    Returns
    -------
    numpy.ndarray
        Litres per kilometre at the current rate [l/km].
    """
    fc = np.asarray(fc_lps, dtype=float)
    v = np.asarray(speed_kmh, dtype=float)
    safe_v = np.where(v > 0.0, v, 1.0)
    return np.where(v > 0.0, 3600.0 * fc / safe_v, np.nan)


def intake_air_mg_from_maf(maf_gps, rpm_rpm, cylinders: int) -> np.ndarray:
    """Intake air per cylinder per engine cycle from mass air flow.

    Parameters
    ----------
    maf_gps : array_like
        Mass air flow of the engine [g/s] (OBD PID 0x10).
    rpm_rpm : array_like
        Engine speed [1/min]; where it is ≤ 0 the result is NaN.
    cylinders : int
        Number of cylinders [-].

    Returns
    -------
    numpy.ndarray
        ``maf·1000·120 / (rpm·cylinders)`` [mg/cycle], the same per-cylinder, per-injection basis as FM.
    """
    cyl = _positive("cylinders", cylinders)
    maf = np.asarray(maf_gps, dtype=float)
    return maf * 1000.0 / _cycles_per_second(rpm_rpm, cyl)


@dataclass(frozen=True)
class FilterRules:
    """Thresholds of the thesis's refinement rules (§3.3); applied in the order documented in the module.

    Parameters
    ----------
    fm_min_mg : float
        Rows with smoothed FM below this are removed [mg] (thesis: idle consumption with A/C on).
    fc_max_l_per_km : float
        Rows with FC_km above this are removed [l/km] (thesis: above the manufacturer's maximum).
    speed_min_kmh : float
        Rows slower than this are removed [km/h] (stop-and-go regime).
    fm_window_s : int
        Length of the FM moving average [s], an odd number for the centred window.
    fm_centred : bool
        Centred window (offline, default) or trailing window (live).
    """

    fm_min_mg: float = 8.62
    fc_max_l_per_km: float = 0.12
    speed_min_kmh: float = 10.0
    fm_window_s: int = 5
    fm_centred: bool = True

    def __post_init__(self) -> None:
        for name in ("fm_min_mg", "fc_max_l_per_km", "speed_min_kmh"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite non-negative number, got {value!r}")
        if int(self.fm_window_s) != self.fm_window_s or self.fm_window_s < 1:
            raise ValueError(f"fm_window_s must be a positive integer, got {self.fm_window_s!r}")
        if self.fm_centred and self.fm_window_s % 2 == 0:
            raise ValueError(f"fm_window_s must be odd for a centred window, got {self.fm_window_s!r}")


#: Rule names in the order they are applied.
RULE_ORDER = ("missing", "speed_min", "fm_min", "fc_max")


@dataclass(frozen=True)
class FuelDataset:
    """A driver's fuel-model dataset (thesis §3.3).

    Attributes
    ----------
    data : pandas.DataFrame
        One row per retained second, columns of :data:`DATASET_COLUMNS` (``IntakeAir`` only when known).
    removed : dict[str, int]
        Rows removed by each rule, in :data:`RULE_ORDER`, counted on the rows reaching the rule.
    n_in : int
        Rows of the 1 Hz grid before the rules.
    n_out : int
        Rows kept.
    sources : dict[str, str]
        Where FM, IntakeAir and acc came from (e.g. ``{"FM": "fuel_rate_lps via eq. 34"}``).
    warnings : tuple[str, ...]
        Things a user should know (e.g. a sample rate below 1 Hz).
    """

    data: pd.DataFrame
    removed: dict[str, int]
    n_in: int
    n_out: int
    sources: dict[str, str] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()


def resample_1hz(trace_df: pd.DataFrame, mean_columns: tuple[str, ...] = ("acc_mps2",)) -> pd.DataFrame:
    """Resample a trace onto whole seconds.

    Row ``t_k`` summarises the window ``(t_k − 1, t_k]``: columns in ``mean_columns`` take the mean of the
    window's valid samples, the others the last valid sample. The grid starts at the first second whose
    whole window lies inside the trace and ends at the last second the trace reaches; seconds without
    any sample are kept as rows of NaN, so the grid is complete between them.

    Parameters
    ----------
    trace_df : pandas.DataFrame
        Numeric columns indexed by ``t_s`` [s], strictly increasing.
    mean_columns : tuple of str
        Columns averaged over the window (acceleration).

    Returns
    -------
    pandas.DataFrame
        Indexed by the integer seconds ``t_s`` [s].
    """
    t = _time_index(trace_df)
    bins = np.ceil(t - _GRID_EPS_S).astype(np.int64)
    first = int(np.ceil(t[0] + 1.0 - _GRID_EPS_S))  # first second whose window (t_k - 1, t_k] is covered
    last = int(np.floor(t[-1] + _GRID_EPS_S))  # last second reached by the trace
    inside = (bins >= first) & (bins <= last)
    if not inside.any():
        raise ValueError(f"trace_df must span at least one whole second, spans {t[-1] - t[0]!r} s")
    k, n = bins[inside] - first, last - first + 1  # each sample's row; non-decreasing, as t
    out = {}
    for name in trace_df.columns:
        column = trace_df[name]
        if isinstance(column.dtype, np.dtype) and column.dtype.kind == "f":
            v = column.to_numpy(dtype=float)[inside]
        else:
            v = pd.to_numeric(column, errors="coerce").to_numpy(dtype=float, na_value=np.nan)[inside]
        valid = ~np.isnan(v)
        kv, v = k[valid], v[valid]
        row = np.full(n, np.nan)
        if name in mean_columns:
            count = np.bincount(kv, minlength=n)
            np.divide(np.bincount(kv, weights=v, minlength=n), count, out=row, where=count > 0)
        elif kv.size:
            ends = np.flatnonzero(np.append(kv[1:] != kv[:-1], True))  # each row's last valid sample
            row[kv[ends]] = v[ends]
        out[name] = row
    grid = np.arange(first, last + 1, dtype=float)
    return pd.DataFrame(out, index=pd.Index(grid, name="t_s"), columns=list(trace_df.columns))


def smooth_fm(fm_1hz: pd.Series, window_s: int = 5, centred: bool = True) -> pd.Series:
    """Moving average of fuel metering on a complete 1 Hz grid (all ``window_s`` samples required).

    Parameters
    ----------
    fm_1hz : pandas.Series
        Fuel metering on consecutive whole seconds [mg].
    window_s : int
        Window length [s].
    centred : bool
        Centred window ``t − w//2 … t + w//2`` (default) or trailing ``t − w + 1 … t``.

    Returns
    -------
    pandas.Series
        Smoothed FM [mg]; NaN where the window is incomplete.
    """
    return fm_1hz.rolling(int(window_s), center=bool(centred), min_periods=int(window_s)).mean()


def _time_index(trace_df: pd.DataFrame) -> np.ndarray:
    if not isinstance(trace_df, pd.DataFrame):
        raise ValueError(f"trace_df must be a pandas DataFrame, got {type(trace_df).__name__}")
    if len(trace_df) < 2:
        raise ValueError(f"trace_df must have at least 2 rows, got {len(trace_df)}")
    t = np.asarray(trace_df.index, dtype=float)
    if not np.all(np.isfinite(t)):
        raise ValueError("trace_df index t_s must be finite")
    if np.any(np.diff(t) <= 0.0):
        bad = int(np.argmax(np.diff(t) <= 0.0)) + 1
        raise ValueError(f"trace_df index t_s must be strictly increasing; t_s[{bad}] = {t[bad]!r}")
    return t


def _column(trace_df: pd.DataFrame, name: str) -> np.ndarray:
    return pd.to_numeric(trace_df[name], errors="coerce").to_numpy(dtype=float, na_value=np.nan)


def _derived_acc_mps2(t_s: np.ndarray, speed_mps: np.ndarray) -> np.ndarray:
    """Acceleration [m/s²] from the smoothed speed, restarted at each recording segment (never across a pause)."""
    return smooth_kinematics(t_s, speed_mps=speed_mps, segment_starts=segments_of(t_s)[:, 0]).a_f_mps2


def build_fuel_dataset(
    trace_df: pd.DataFrame,
    *,
    cylinders: int,
    fuel_density_g_per_l: float,
    driver: str = "driver",
    rules: FilterRules = FilterRules(),
) -> FuelDataset:
    """Build the 1 Hz fuel-model dataset of one trace (thesis §3.3).

    Parameters
    ----------
    trace_df : pandas.DataFrame
        Canonical trace indexed by ``t_s`` [s] (any rate, typically 10 Hz). Required: ``speed_mps`` [m/s],
        ``rpm`` [1/min], ``gas_pedal_pct`` [%] and ``fuel_mg_per_injection`` [mg] or ``fuel_rate_lps``
        [l/s]. Optional: ``acc_mps2`` [m/s²] (else derived from speed), ``intake_air_mg_per_cycle``
        [mg] or ``maf_gps`` [g/s].
    cylinders : int
        Number of cylinders [-].
    fuel_density_g_per_l : float
        Fuel density [g/l].
    driver : str
        Group label written to the ``driver`` column.
    rules : FilterRules
        Smoothing window and refinement thresholds.

    Returns
    -------
    FuelDataset
        The retained rows and how many rows each rule removed.
    """
    t = _time_index(trace_df)
    cyl = _positive("cylinders", cylinders)
    rho = _positive("fuel_density_g_per_l", fuel_density_g_per_l)
    for name in ("speed_mps", "rpm", "gas_pedal_pct"):
        if name not in trace_df.columns:
            raise ValueError(f"trace_df lacks required column {name!r}; has {list(trace_df.columns)}")
    speed = _column(trace_df, "speed_mps")
    rpm = _column(trace_df, "rpm")
    sources: dict[str, str] = {}
    warnings: list[str] = []

    if "fuel_mg_per_injection" in trace_df.columns:
        fm = _column(trace_df, "fuel_mg_per_injection")
        sources["FM"] = "fuel_mg_per_injection"
    elif "fuel_rate_lps" in trace_df.columns:
        fm = fm_from_fuel_rate_lps(_column(trace_df, "fuel_rate_lps"), rpm, cyl, rho)
        sources["FM"] = "fuel_rate_lps via inverse eq. 34"
    else:
        raise ValueError(
            "trace_df needs 'fuel_mg_per_injection' or 'fuel_rate_lps' for the fuel-model dataset"
        )

    intake = None
    if "intake_air_mg_per_cycle" in trace_df.columns:
        intake = _column(trace_df, "intake_air_mg_per_cycle")
        sources["IntakeAir"] = "intake_air_mg_per_cycle"
    elif "maf_gps" in trace_df.columns:
        intake = intake_air_mg_from_maf(_column(trace_df, "maf_gps"), rpm, cyl)
        sources["IntakeAir"] = "maf_gps per cylinder per cycle"

    acc = _column(trace_df, "acc_mps2") if "acc_mps2" in trace_df.columns else np.full(t.size, np.nan)
    imu = np.isfinite(acc)
    if imu.all():
        sources["acc"] = "acc_mps2 (IMU)"
    elif imu.any():
        acc = np.where(imu, acc, _derived_acc_mps2(t, speed))
        sources["acc"] = f"acc_mps2 (IMU), {int((~imu).sum())} missing samples derived from speed_mps"
    else:
        acc = _derived_acc_mps2(t, speed)
        sources["acc"] = "derived from speed_mps (Kalman/RTS)"

    median_dt = float(np.median(np.diff(t)))
    if median_dt > 1.0:
        warnings.append(
            f"sample interval {median_dt:.3g} s is longer than the 1 s grid; empty seconds are missing"
        )

    columns = {
        "speed_mps": speed,
        "rpm": rpm,
        "gas_pedal_pct": _column(trace_df, "gas_pedal_pct"),
        "fm_mg": fm,
        "acc_mps2": acc,
    }
    if intake is not None:
        columns["intake_mg"] = intake
    native = pd.DataFrame(columns, index=pd.Index(t, name="t_s"))
    per_s = resample_1hz(native, mean_columns=("acc_mps2",))

    fm_s = smooth_fm(per_s["fm_mg"], rules.fm_window_s, rules.fm_centred).to_numpy()
    speed_kmh = per_s["speed_mps"].to_numpy() * _MS_TO_KMH
    rpm_s = per_s["rpm"].to_numpy()
    fc = fuel_rate_lps_from_fm(fm_s, rpm_s, cyl, rho)
    data = pd.DataFrame(
        {
            "t_s": per_s.index.to_numpy(dtype=float),
            "FM": fm_s,
            "v2": per_s["speed_mps"].to_numpy() ** 2 / 100.0,
            "acc": per_s["acc_mps2"].to_numpy(),
            "GasPedal": per_s["gas_pedal_pct"].to_numpy(),
        }
    )
    if intake is not None:
        data["IntakeAir"] = per_s["intake_mg"].to_numpy()
    data["RPM"] = rpm_s
    data["speed_kmh"] = speed_kmh
    data["fc_lps"] = fc
    data["fc_l_per_km"] = fc_l_per_km(fc, speed_kmh)

    required = ["FM", "v2", "acc", "GasPedal", "RPM"] + (["IntakeAir"] if intake is not None else [])
    n_in = len(data)
    removed: dict[str, int] = {}
    keep = np.ones(n_in, dtype=bool)
    with np.errstate(invalid="ignore"):
        drops = {
            "missing": data[required].isna().any(axis=1).to_numpy(),
            "speed_min": speed_kmh < rules.speed_min_kmh,
            "fm_min": fm_s < rules.fm_min_mg,
            "fc_max": data["fc_l_per_km"].to_numpy() > rules.fc_max_l_per_km,
        }
    for name in RULE_ORDER:
        hit = keep & drops[name]
        removed[name] = int(hit.sum())
        keep &= ~hit
    out = data.loc[keep].reset_index(drop=True)
    out["driver"] = pd.Series([str(driver)] * len(out), dtype="string")
    return FuelDataset(
        data=out, removed=removed, n_in=n_in, n_out=len(out), sources=sources, warnings=tuple(warnings)
    )


def design_frame(
    speed_mps, acc_mps2, gas_pedal_pct, rpm_rpm=None, intake_air_mg=None, grade_rad=None
) -> pd.DataFrame:
    """Per-sample regressors with the thesis's names, for simulated or observed driving.

    Parameters
    ----------
    speed_mps : array_like
        Speed [m/s].
    acc_mps2 : array_like
        Acceleration [m/s²].
    gas_pedal_pct : array_like
        Accelerator pedal travel [%].
    rpm_rpm : array_like, optional
        Engine speed [1/min] → column ``RPM``.
    intake_air_mg : array_like, optional
        Intake air per cylinder per cycle [mg] → column ``IntakeAir``.
    grade_rad : array_like, optional
        Road grade [rad] → column ``grade_rad`` (the power-based models' m·g·sin θ).

    Returns
    -------
    pandas.DataFrame
        Columns ``v2`` [(m/s)²/100], ``acc``, ``GasPedal``, ``speed_kmh`` and ``RPM``/``IntakeAir``/``grade_rad``
        when given.
    """
    arrays = {
        "speed_mps": speed_mps,
        "acc_mps2": acc_mps2,
        "gas_pedal_pct": gas_pedal_pct,
        "rpm_rpm": rpm_rpm,
        "intake_air_mg": intake_air_mg,
        "grade_rad": grade_rad,
    }
    values = {k: np.atleast_1d(np.asarray(v, dtype=float)) for k, v in arrays.items() if v is not None}
    n = len(values["speed_mps"])
    for name, arr in values.items():
        if arr.ndim != 1 or len(arr) != n:
            raise ValueError(f"{name} must be 1-D with {n} samples like speed_mps, got shape {arr.shape}")
    v = values["speed_mps"]
    frame = pd.DataFrame(
        {
            "v2": v**2 / 100.0,
            "acc": values["acc_mps2"],
            "GasPedal": values["gas_pedal_pct"],
            "speed_kmh": v * _MS_TO_KMH,
        }
    )
    if "rpm_rpm" in values:
        frame["RPM"] = values["rpm_rpm"]
    if "intake_air_mg" in values:
        frame["IntakeAir"] = values["intake_air_mg"]
    if "grade_rad" in values:
        frame["grade_rad"] = values["grade_rad"]
    return frame
