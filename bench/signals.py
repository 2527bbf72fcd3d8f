"""Benchmark: Kalman/RTS kinematics and the fuel-dataset builder on one hour of 10 Hz data.

Peers in the same run: a straightforward numpy implementation of the same Kalman/RTS equations (one Python
iteration per sample, ``np.linalg.solve`` for the smoother gain); for the dataset builder, nothing fast
exists to compare with, so the figure is reported against the hour of driving it covers (real-time factor).

Run: ``.venv/bin/python bench/signals.py [--cpu-time]``. One line per figure.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pandas as pd

from app.engine import kalman
from app.engine.signals import build_fuel_dataset

N = 36_000  # one hour at 10 Hz
DT = 0.1


def _trace(rng):
    t = np.arange(N) * DT
    a_l = 0.6 * np.sin(t / 7.0) + 0.3 * np.sin(t / 3.1 + 0.5)
    a_f = 0.5 * np.sin(t / 6.0 + 1.0) + 0.25 * np.sin(t / 2.3)
    v_l = 20.0 + np.cumsum(a_l) * DT
    v_f = 19.0 + np.cumsum(a_f) * DT
    gap = 30.0 + np.cumsum(v_l - v_f) * DT
    meas = {
        "gap_m": gap + rng.normal(0, 0.3, N),
        "rel_speed_mps": v_l - v_f + rng.normal(0, 0.2, N),
        "speed_mps": v_f + rng.normal(0, 0.15, N),
        "acc_mps2": a_f + rng.normal(0, 0.1, N),
    }
    return t, meas


def numpy_peer(t, z, noise: kalman.KalmanNoise):
    """The same filter + RTS smoother, written plainly with numpy (no resets: leader always present)."""
    n = t.size
    h = np.array([[1, 0, 0, 0, 0], [0, -1, 0, 1, 0], [0, 1, 0, 0, 0], [0, 0, 1, 0, 0]], dtype=float)
    r = noise.measurement_sd() ** 2
    tmat = np.zeros((5, 6))
    tmat[0, 0], tmat[0, 3] = -1.0, 1.0
    tmat[1, 1] = tmat[2, 2] = tmat[3, 4] = tmat[4, 5] = 1.0
    x = np.zeros(5)
    p = np.diag(kalman._DIFFUSE)
    xs, ps, xp, pp, fs = np.zeros((n, 5)), np.zeros((n, 5, 5)), np.zeros((n, 5)), np.zeros((n, 5, 5)), []
    for k in range(n):
        if k:
            dt = t[k] - t[k - 1]
            f = np.eye(5)
            f[0, 1:] = [-dt, -dt * dt / 2, dt, dt * dt / 2]
            f[1, 2] = f[3, 4] = dt
            b = np.array(
                [
                    [dt**5 / 20, dt**4 / 8, dt**3 / 6],
                    [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                    [dt**3 / 6, dt**2 / 2, dt],
                ]
            )
            q6 = np.zeros((6, 6))
            q6[:3, :3] = noise.jerk_psd_follower * b
            q6[3:, 3:] = noise.jerk_psd_leader * b
            x = f @ x
            p = f @ p @ f.T + tmat @ q6 @ tmat.T
            fs.append(f)
        xp[k], pp[k] = x, p
        for m in range(4):
            if np.isnan(z[k, m]):
                continue
            ph = p @ h[m]
            s = h[m] @ ph + r[m]
            x = x + ph * (z[k, m] - h[m] @ x) / s
            p = p - np.outer(ph, ph) / s
        xs[k], ps[k] = x, p
    for k in range(n - 2, -1, -1):
        g = np.linalg.solve(pp[k + 1], fs[k] @ ps[k]).T
        xs[k] = xs[k] + g @ (xs[k + 1] - xp[k + 1])
        ps[k] = ps[k] + g @ (ps[k + 1] - pp[k + 1]) @ g.T
    return xs


def _best(fn, repeat, clock):
    best = np.inf
    for _ in range(repeat):
        t0 = clock()
        out = fn()
        best = min(best, clock() - t0)
    return best, out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cpu-time", action="store_true", help="process CPU time instead of wall clock")
    args = parser.parse_args()
    clock = time.process_time if args.cpu_time else time.perf_counter
    rng = np.random.default_rng(0)
    t, meas = _trace(rng)
    noise = kalman.DEFAULT_NOISE
    kalman.smooth_kinematics(t[:100], **{k: v[:100] for k, v in meas.items()})  # compile / load cache

    smooth_s, k = _best(lambda: kalman.smooth_kinematics(t, **meas, noise=noise), 5, clock)
    filter_s, _ = _best(lambda: kalman.filter_kinematics(t, **meas, noise=noise), 5, clock)
    z = np.column_stack([meas["gap_m"], meas["rel_speed_mps"], meas["speed_mps"], meas["acc_mps2"]])
    peer_s, peer = _best(lambda: numpy_peer(t, z, noise), 1, clock)
    diff = float(np.max(np.abs(peer[:, 1] - k.v_f_mps)))
    print(
        f"kalman smooth_kinematics, 1 h @ 10 Hz ({N} samples): {smooth_s * 1e3:.1f} ms "
        f"({N / smooth_s / 1e6:.2f} M samples/s)"
    )
    print(f"kalman filter_kinematics, 1 h @ 10 Hz: {filter_s * 1e3:.1f} ms")
    print(
        f"numpy per-step peer (filter + RTS): {peer_s:.2f} s; ratio peer/numba = {peer_s / smooth_s:.0f}x; "
        f"max |v_F peer - numba| = {diff:.1e} m/s"
    )

    tune_t = t[:6000]
    tune_s, res = _best(lambda: kalman.tune_noise(tune_t, **{k: v[:6000] for k, v in meas.items()}), 1, clock)
    print(
        f"tune_noise, 10 min @ 10 Hz, 6 parameters: {tune_s:.2f} s ({res.nit} iterations, "
        f"converged={res.converged})"
    )

    trace = pd.DataFrame(
        {
            "speed_mps": meas["speed_mps"],
            "rpm": 900 + 60 * meas["speed_mps"],
            "gas_pedal_pct": np.clip(20 + 10 * meas["acc_mps2"], 0, 100),
            "fuel_mg_per_injection": 15 + rng.normal(0, 2, N),
            "acc_mps2": meas["acc_mps2"],
        },
        index=pd.Index(t, name="t_s"),
    )
    ds_s, ds = _best(lambda: build_fuel_dataset(trace, cylinders=4, fuel_density_g_per_l=825.0), 5, clock)
    print(
        f"build_fuel_dataset, 1 h @ 10 Hz -> {ds.n_in} s grid: {ds_s * 1e3:.1f} ms "
        f"({3600 / ds_s:,.0f}x real time)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
