"""Benchmark: a vehicle calibrated from ``--hours`` of its trips (additive statistics), one hour re-scored.

Figures (one line each):
(a) per-trip statistics (``calibration.trip_statistics``: grid, Kalman, 1 s rows, histograms) over the
    synthetic trips of one car, seconds per trace hour;
(b) the calibration recomputed from the totals (``calibration.calibrate``: every candidate, BIC choice,
    dynamics), seconds and rows;
(c) peers on the same 1 s rows: refitting the chosen formula from all rows at once (numpy lstsq) and
    statsmodels OLS, seconds and max |Δβ| against (b);
(d) one hour scored with the calibration (``pipeline.score_trip(..., calibration=...)``) and without it,
    CPU seconds and their ratio (target < 0.5 s CPU, bench/eco_driver.py);
(e) the replay check of that held-out hour (``calibration.replay_error``).

Run: ``.venv/bin/python bench/calibration.py [--hours 100] [--trip-hours 1] [--repeat 3]``
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy import optimize

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.engine import calibration as cal
from app.engine import pipeline, vehicle
from app.engine.calibration.features import RESPONSE
from app.engine.calibration.fuel import MASS_FACTOR_RANGE, STAT_COLUMNS, column_map
from app.engine.synth import traffic


def _best(fn, repeat: int):
    wall = cpu = math.inf
    out = None
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall = min(wall, time.perf_counter() - w0)
        cpu = min(cpu, time.process_time() - c0)
    return wall, cpu, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=100.0)
    ap.add_argument("--trip-hours", type=float, default=1.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    base = vehicle.load_profile("diesel_mpv")
    d = base.to_dict()
    d.update(name="bench_car", mass_kg=base.mass_kg * 1.2, gear_ratios=[g * 0.9 for g in base.gear_ratios])
    car = vehicle.VehicleProfile.from_dict(d)
    truth = cal.CalibratedFuelModel(
        "power",
        ("(Intercept)", "D", "P", "P2"),
        (0.4, -0.25, 0.1, 0.002),
        cal.PowerParams.from_profile(car),
        random_terms=(),
    )
    power = cal.PowerParams.from_profile(base)
    n_trips = max(1, round(args.hours / args.trip_hours))
    roads = ("rural", "urban", "highway", "congested")
    print(
        f"machine: nproc={os.cpu_count()}, load average {os.getloadavg()[0]:.1f}; {n_trips} synthetic trips of "
        f"{args.trip_hours:g} h (10 Hz) of one car unlike the profiles"
    )
    total, rows, groups, t_gen, t_stats, c_stats = None, [], [], 0.0, 0.0, 0.0
    for k in range(n_trips):
        w0 = time.perf_counter()
        df, _ = traffic.make_trip(
            roads[k % 4],
            args.trip_hours * 3600.0,
            profile=car,
            fuel_model=truth,
            rng=np.random.default_rng(k),
        )
        t_gen += time.perf_counter() - w0
        w0, c0 = time.perf_counter(), time.process_time()
        s = cal.trip_statistics(df, power, base, driver=f"d{k % 5}", rows_out=rows)
        groups.append(np.full(rows[-1].shape[0], k % 5))
        t_stats += time.perf_counter() - w0
        c_stats += time.process_time() - c0
        total = s if total is None else total + s
    hours = n_trips * args.trip_hours
    print(
        f"(a) trip statistics: {c_stats:.1f} s CPU ({t_stats:.1f} s wall) for {hours:g} h = "
        f"{c_stats / hours:.3f} s CPU per trace hour (trip generation {t_gen:.1f} s, not counted)"
    )
    w_cal, c_cal, c = _best(
        lambda: cal.calibrate(total, base.name, fuel_type="diesel", power=power), args.repeat
    )
    print(
        f"(b) calibrate from the totals: {c_cal:.3f} s CPU ({w_cal:.3f} s wall), {total.n_rows} rows of 1 s, "
        f"5 drivers, chosen {c.fuel_model.name} {c.fuel_model.formula}, β {np.round(c.fuel_model.beta, 5).tolist()}"
        f" (truth {list(truth.beta)}), mass factor {c.candidates['mass_factor']:.3f} (truth 1.2); status {c.status}"
    )
    dm = c.dynamics
    print(
        f"    the simulated car: mass {dm['mass_kg']['value']:.0f} kg ({dm['mass_kg']['source']}; truth "
        f"{car.mass_kg:.0f} kg at the profile's C_dA), C_dA {dm['cd_a_m2']['value']:.3f} m² "
        f"({dm['cd_a_m2']['source']}), C_r {dm['cr']['value']:.4f} ({dm['cr']['source']})"
    )
    u_all = np.concatenate(rows)
    groups = np.concatenate(groups)
    # the chosen formula's design at its mass factor, less the held intercept: the same columns the
    # statistics fit (pooled fixed effects, before the driver LMM), for the peers
    chosen = next(f for f in c.candidates["fits"] if f["name"] == c.fuel_model.name)
    held = chosen["intercept_held_mlps"]
    free = tuple(t for t in c.fuel_model.terms if not (held is not None and t == "(Intercept)"))
    t = column_map((*free, RESPONSE), chosen["mass_factor"])
    if held is not None:
        t[STAT_COLUMNS.index("(Intercept)"), -1] = -held
    x_all = u_all @ t
    beta_stats = np.array([chosen["fixed_effects"][k] for k in free])
    terms = (*free, RESPONSE)

    def rows_profile_search():  # the same φ search as the statistics', each RSS from all the rows
        def rss(x):
            m = column_map(terms, math.exp(x))
            if held is not None:
                m[STAT_COLUMNS.index("(Intercept)"), -1] = -held
            xy = u_all @ m
            return np.linalg.lstsq(xy[:, :-1], xy[:, -1], rcond=None)[1][0]

        grid = np.linspace(*np.log(MASS_FACTOR_RANGE), 25)
        k = int(np.argmin([rss(x) for x in grid]))
        res = optimize.minimize_scalar(
            rss, bounds=(grid[max(k - 1, 0)], grid[min(k + 1, 24)]), method="bounded"
        )
        return math.exp(res.x)

    w_np, c_np, beta_np = _best(
        lambda: np.linalg.lstsq(x_all[:, :-1], x_all[:, -1], rcond=None)[0], args.repeat
    )
    _, c_ps, phi_rows = _best(rows_profile_search, 1)
    line = (
        f"(c) peers on the same {x_all.shape[0]} rows at the chosen φ = {chosen['mass_factor']:.3f}: numpy lstsq "
        f"{c_np:.3f} s CPU ({w_np:.3f} s wall), max |Δβ| {np.max(np.abs(beta_np - beta_stats)):.2e}; "
        f"the φ profile search of the chosen formula on the rows {c_ps:.2f} s CPU ({c_ps / c_cal:.1f}× the whole of "
        f"(b)), φ {phi_rows:.4f}"
    )
    try:
        import statsmodels.api as sm

        _, c_sm, fit = _best(lambda: sm.OLS(x_all[:, -1], x_all[:, :-1]).fit(), args.repeat)
        line += f"; statsmodels OLS {c_sm:.3f} s CPU, max |Δβ| {np.max(np.abs(fit.params - beta_stats)):.2e}"
        y = x_all[:, -1]
        x = x_all[:, :-1]
        _, c_ml, mfit = _best(lambda: sm.MixedLM(y, x, groups=groups).fit(reml=False, method="lbfgs"), 1)
        beta_lmm = np.array([c.fuel_model.fixed_effects[k] for k in free])
        line += (
            f"; statsmodels MixedLM (random intercept per driver, ML) {c_ml:.2f} s CPU ({c_ml / c_cal:.1f}× (b)), "
            f"max |Δβ| vs the calibration's driver LMM {np.max(np.abs(np.asarray(mfit.fe_params) - beta_lmm)):.2e}"
        )
    except ImportError:
        line += "; statsmodels not installed"
    print(line)
    df, _ = traffic.make_trip("rural", 3600.0, profile=car, fuel_model=truth, rng=np.random.default_rng(999))
    pipeline.score_trip(df.iloc[:1300], calibration=c)  # compiled kernels from the numba cache
    w_with, c_with, res = _best(lambda: pipeline.score_trip(df, calibration=c), args.repeat)
    w_without, c_without, _ = _best(lambda: pipeline.score_trip(df, "diesel_mpv", None), args.repeat)
    print(
        f"(d) one hour scored with the calibration: {c_with:.3f} s CPU ({w_with:.3f} s wall), replay error "
        f"{res.totals['replay_error_pct']:+.2f} %, trip ratio {res.totals['observed_l'] / res.totals['eco_l']:.3f}; "
        f"without: {c_without:.3f} s CPU ({w_without:.3f} s wall); with/without {c_with / c_without:.2f}×; "
        "target < 0.5 s CPU"
    )
    r = cal.replay_error(c, df)
    print(
        f"(e) replay check of that hour (held out): {r['trip_pct']:+.2f} % over the trip, per-minute median "
        f"|error| {r['minute_median_abs_pct']:.2f} % ({r['n_minutes']} minutes); target ±5 %, ≤ 15 %"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
