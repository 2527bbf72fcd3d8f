"""Eco library: the car-following parameters an eco-driver uses, per traffic regime (thesis §4.1–4.2).

The human-like linear ACC (thesis §4.1, Bifulco et al. 2011; ``car_following``) wants the change of gap
over the next control step

    Δs*(t+Δt) = β0 + β1·v_L(t) + β2·v_F(t) + β3·s(t)                                          (ACC model)

with equilibrium (v_L = v_F = v, Δs* = 0) at the gap s = s0 + T·v: stand-still gap s0 = −β0/β3 and time
gap T = −(β1+β2)/β3. The sampler turns Δs* into the acceleration a* = 2(Δt(v_L − v_F) − Δs*)/Δt².

Built-in eco parameters
-----------------------
The default set is derived from the textbook constant-time-headway controller
``a = k_s·(s − s0 − T·v_F) + k_v·(v_L − v_F)``: inserting it into the sampler and solving for Δs* gives

    β0 = ½Δt²·k_s·s0,   β1 = Δt − ½Δt²·k_v,   β2 = −Δt + ½Δt²·(k_v + k_s·T),   β3 = −½Δt²·k_s

(``eco_beta_for``, which is ``car_following.beta_from_physical``). The follower's speed then answers the
leader's through G(s) = (k_v·s + k_s) / (s² + (k_v + k_s·T)·s + k_s), with natural frequency ω_n = √k_s and
damping ratio ζ = (k_v + k_s·T)/(2√k_s); it is string-stable (|G(jω)| ≤ 1 for all ω) iff
``2·k_v·T + k_s·T² ≥ 2``. The eco values are chosen for fuel, not reaction: long time gaps (1.8–2.2 s,
above the ~1.2–1.5 s human median, so the car can coast on the leader's decelerations instead of braking),
soft gap gains k_s = 0.06–0.10 s⁻² (ω_n ≈ 0.25–0.32 rad/s, damping ratio ≥ 1, no overshoot, no oscillating
throttle) and speed gains k_v = 0.40–0.50 s⁻¹ that satisfy the string-stability inequality in every band.

Selection rule (``EcoLibrary.select``)
--------------------------------------
The traffic regime of a minute is its speed band: the band of the minute's mean leader speed (own speed
when no leader was seen), bands [0,30), [30,60), [60,90), [90,∞) km/h. Then:

1. among the learned entries of that band with at least ``min_support`` supporting minutes, take the one
   with the lowest observed/eco ratio; ties → the longer time gap;
2. else the same rule over the learned entries of the neighbouring bands (one band below and above);
3. else the built-in default entry of the band (``DEFAULT_ECO_LIBRARY``).

Learned entries come from minutes that beat the eco-driver (ratio < 1.0, thesis §4.2) at a time gap an ACC
may keep (``MIN_ECO_TIME_GAP_S``, 0.8 s, up to 5 s; and a trusted law): ``with_candidates``
merges the candidates of one source (driver) and band into one entry (β averaged with the number of minutes
as weight, ratio averaged likewise), so support counts minutes of the same behaviour.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Any

import numpy as np

from app.engine import car_following

SPEED_BAND_EDGES_KMH: tuple[float, ...] = (0.0, 30.0, 60.0, 90.0, math.inf)
"""Edges of the traffic-regime speed bands [km/h]; band i is [edges[i], edges[i+1])."""

ECO_DT_S = 0.1
"""Control step the eco β are expressed for [s] (10 Hz, the thesis's sensor rate)."""


def refusal(c: EcoEntry) -> str | None:
    """Why ``with_candidates`` does not merge candidate ``c``, in words; None when it does: a learned minute that
    beat the eco-driver (ratio < 1.0), with a time gap an ACC may keep (``MIN_ECO_TIME_GAP_S`` up to the plausible
    5 s), a plausible stand-still gap and a trusted law (``car_following.law_flag`` None)."""
    if not c.learned:
        return "a built-in default, not learned"
    if not (math.isfinite(c.ratio) and c.ratio < 1.0):
        return f"its ratio {c.ratio:.3f} did not beat the eco-driver"
    low, high = MIN_ECO_TIME_GAP_S, MAX_ECO_TIME_GAP_S
    if not c.time_gap_s >= low:
        return f"its time gap {c.time_gap_s:.2f} s is below the {low:g} s an ACC may keep"
    if not c.time_gap_s <= high:
        return f"its time gap {c.time_gap_s:.2f} s is above the plausible {high:g} s"
    if not PLAUSIBLE_STANDSTILL_GAP_M[0] <= c.standstill_gap_m <= PLAUSIBLE_STANDSTILL_GAP_M[1]:
        return (
            f"its stand-still gap {c.standstill_gap_m:.1f} m is outside the plausible "
            f"{PLAUSIBLE_STANDSTILL_GAP_M[0]:g}-{PLAUSIBLE_STANDSTILL_GAP_M[1]:g} m"
        )
    if not _law_trusted(tuple(map(float, c.beta))):
        return "its law is not trusted (not physical, unstable or oscillating)"
    return None


@lru_cache(maxsize=65536)
def _law_trusted(beta: tuple[float, ...]) -> bool:
    """Whether the law of ``beta`` (at ``ECO_DT_S``) is trusted (``car_following.law_flag`` None). Memoised: a
    scoring worker merges the same stored candidates into the library of every trip it scores."""
    return car_following.law_flag(car_following.law_stability(beta, ECO_DT_S)) is None


ECO_LIMITS = car_following.AccLimits(a_min_mps2=-3.0, a_max_mps2=1.5, jerk_max_mps3=2.5)
"""Profiler limits of the eco-driver: gentler acceleration and jerk than a human (tutor limits unchanged)."""

MIN_SUPPORT_MINUTES = 3
"""Default number of eco minutes a learned entry needs before it is used."""

MIN_ECO_TIME_GAP_S = 0.8
"""The shortest time gap a learned entry may have [s]: the shortest an ACC may offer (ISO 15622's lower bound
of its selectable time gaps). Fuel alone does not keep tailgating out of the library: with the thesis's start of
each minute at the follower's observed state (``ScoreConfig(eco_start="observed")``), behind the same leader on a
rural road or a highway a 0.7 s follower burns 1.5-6 % less than the eco-driver by a calibrated power-based fuel
model, because the eco-driver spends every minute dropping back to its own gap and accelerating again; its minutes
then beat the eco-driver and would become the band's eco entry (tests/engine/test_eco_library.py). The default
start at the eco-driver's own gap removes that transient (the 0.7 s follower then costs 3-4 % more), and minutes
below 1 by the replay's noise remain: the eco-driver must also be one an ACC could be."""
MAX_ECO_TIME_GAP_S = 5.0
"""The longest plausible time gap of a learned entry [s]."""
PLAUSIBLE_STANDSTILL_GAP_M = (0.0, 25.0)


def band_of(speed_kmh: float) -> int:
    """Index of the speed band containing ``speed_kmh`` [km/h] (negative or NaN speeds → ValueError)."""
    if not np.isfinite(speed_kmh) and speed_kmh != math.inf:
        raise ValueError(f"speed_kmh must be a finite number, got {speed_kmh!r}")
    if speed_kmh < 0.0:
        raise ValueError(f"speed_kmh must be >= 0, got {speed_kmh!r}")
    for i in range(len(SPEED_BAND_EDGES_KMH) - 1):
        if speed_kmh < SPEED_BAND_EDGES_KMH[i + 1]:
            return i
    return len(SPEED_BAND_EDGES_KMH) - 2


def band_limits_kmh(band: int) -> tuple[float, float]:
    """(lower, upper) edge of speed band ``band`` [km/h]."""
    if not 0 <= band < len(SPEED_BAND_EDGES_KMH) - 1:
        raise ValueError(f"band must be in [0, {len(SPEED_BAND_EDGES_KMH) - 2}], got {band!r}")
    return SPEED_BAND_EDGES_KMH[band], SPEED_BAND_EDGES_KMH[band + 1]


def eco_beta_for(
    time_gap_s: float,
    standstill_gap_m: float,
    *,
    k_gap_per_s2: float,
    k_speed_per_s: float,
    dt_s: float = ECO_DT_S,
) -> np.ndarray:
    """β of the linear ACC equivalent to a constant-time-headway controller (module docstring).

    Parameters
    ----------
    time_gap_s : float
        Equilibrium time gap T [s], > 0.
    standstill_gap_m : float
        Equilibrium gap at stand-still s0 [m], >= 0.
    k_gap_per_s2 : float
        Gain on the gap error k_s [1/s²], > 0.
    k_speed_per_s : float
        Gain on the relative speed k_v [1/s], >= 0.
    dt_s : float
        Control step Δt [s] the β are used at.

    Returns
    -------
    numpy.ndarray
        (4,) β = [β0 [m], β1 [s], β2 [s], β3 [-]].
    """
    if not time_gap_s > 0.0:
        raise ValueError(f"time_gap_s must be > 0, got {time_gap_s!r}")
    return car_following.beta_from_physical(
        time_gap_s, standstill_gap_m, gap_gain_per_s2=k_gap_per_s2, speed_gain_per_s=k_speed_per_s, dt_s=dt_s
    )


@dataclass(frozen=True)
class EcoEntry:
    """One set of eco ACC parameters for one speed band.

    Attributes
    ----------
    beta : tuple of 4 float
        β0 [m], β1 [s], β2 [s], β3 [-] of the ACC model at Δt = ``ECO_DT_S``.
    band : int
        Speed-band index (``SPEED_BAND_EDGES_KMH``).
    time_gap_s, standstill_gap_m : float
        Implied equilibrium time gap [s] and stand-still gap [m].
    source : str
        ``"default"`` for the built-in set, else who it was learned from (e.g. a driver id).
    ratio : float
        Mean observed/eco fuel ratio of the supporting minutes [-] (NaN for built-in entries).
    n_minutes : int
        Number of supporting minutes (0 for built-in entries).
    """

    beta: tuple[float, float, float, float]
    band: int
    time_gap_s: float
    standstill_gap_m: float
    source: str = "default"
    ratio: float = math.nan
    n_minutes: int = 0

    def __post_init__(self) -> None:
        beta = tuple(float(b) for b in self.beta)
        if len(beta) != 4 or not all(math.isfinite(b) for b in beta):
            raise ValueError(f"beta must be 4 finite numbers, got {self.beta!r}")
        if beta[3] >= 0.0:
            raise ValueError(f"beta[3] must be < 0 (gap feedback), got {beta[3]!r}")
        object.__setattr__(self, "beta", beta)
        band_limits_kmh(self.band)
        if not math.isfinite(self.time_gap_s) or self.time_gap_s <= 0.0:
            raise ValueError(f"time_gap_s must be > 0, got {self.time_gap_s!r}")
        if not math.isfinite(self.standstill_gap_m) or self.standstill_gap_m < 0.0:
            raise ValueError(f"standstill_gap_m must be >= 0, got {self.standstill_gap_m!r}")
        if self.n_minutes < 0:
            raise ValueError(f"n_minutes must be >= 0, got {self.n_minutes!r}")

    @property
    def learned(self) -> bool:
        """True for entries learned from driving (not the built-in default)."""
        return self.source != "default"

    @property
    def band_kmh(self) -> tuple[float, float]:
        """(lower, upper) speed of the entry's band [km/h]."""
        return band_limits_kmh(self.band)

    def beta_array(self) -> np.ndarray:
        """β as a float64 (4,) array for the kernels."""
        return np.array(self.beta, dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dictionary (NaN ratio → None)."""
        return {
            "beta": list(self.beta),
            "band": self.band,
            "band_kmh": [self.band_kmh[0], None if math.isinf(self.band_kmh[1]) else self.band_kmh[1]],
            "time_gap_s": self.time_gap_s,
            "standstill_gap_m": self.standstill_gap_m,
            "source": self.source,
            "ratio": None if math.isnan(self.ratio) else self.ratio,
            "n_minutes": self.n_minutes,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EcoEntry:
        """Inverse of ``to_dict``."""
        ratio = d.get("ratio")
        return cls(
            beta=tuple(d["beta"]),
            band=int(d["band"]),
            time_gap_s=float(d["time_gap_s"]),
            standstill_gap_m=float(d["standstill_gap_m"]),
            source=str(d.get("source", "default")),
            ratio=math.nan if ratio is None else float(ratio),
            n_minutes=int(d.get("n_minutes", 0)),
        )


def default_entry(
    band: int, time_gap_s: float, standstill_gap_m: float, k_gap_per_s2: float, k_speed_per_s: float
) -> EcoEntry:
    """Built-in eco entry of ``band`` from the constant-time-headway gains (see ``eco_beta_for``)."""
    beta = eco_beta_for(time_gap_s, standstill_gap_m, k_gap_per_s2=k_gap_per_s2, k_speed_per_s=k_speed_per_s)
    return EcoEntry(
        beta=tuple(beta),
        band=band,
        time_gap_s=time_gap_s,
        standstill_gap_m=standstill_gap_m,
        source="default",
    )


# (time gap [s], stand-still gap [m], k_s [1/s²], k_v [1/s]) per band; 2·k_v·T + k_s·T² >= 2 in each.
DEFAULT_ECO_GAINS: tuple[tuple[float, float, float, float], ...] = (
    (1.8, 3.0, 0.10, 0.50),  # [0, 30) km/h: urban, stop-and-go edge
    (1.9, 3.0, 0.08, 0.46),  # [30, 60) km/h
    (2.0, 3.0, 0.07, 0.45),  # [60, 90) km/h
    (2.2, 3.0, 0.06, 0.40),  # [90, inf) km/h: motorway
)

DEFAULT_ECO_BETA: np.ndarray = eco_beta_for(2.0, 3.0, k_gap_per_s2=0.07, k_speed_per_s=0.45)
"""A single all-round eco β (the [60, 90) km/h default)."""


@dataclass(frozen=True)
class EcoLibrary:
    """Immutable eco library of one fleet and vehicle class.

    Attributes
    ----------
    entries : tuple of EcoEntry
        Learned entries (any number per band).
    defaults : tuple of EcoEntry
        One built-in entry per band, in band order (the fallback of the selection rule).
    fleet, vehicle_class : str
        What the library belongs to (labels only).
    min_support : int
        Supporting minutes a learned entry needs to be selected.
    """

    entries: tuple[EcoEntry, ...] = ()
    defaults: tuple[EcoEntry, ...] = field(
        default_factory=lambda: tuple(default_entry(i, *g) for i, g in enumerate(DEFAULT_ECO_GAINS))
    )
    fleet: str = ""
    vehicle_class: str = ""
    min_support: int = MIN_SUPPORT_MINUTES

    def __post_init__(self) -> None:
        object.__setattr__(self, "entries", tuple(self.entries))
        object.__setattr__(self, "defaults", tuple(self.defaults))
        n_bands = len(SPEED_BAND_EDGES_KMH) - 1
        if len(self.defaults) != n_bands or [e.band for e in self.defaults] != list(range(n_bands)):
            raise ValueError(f"defaults must hold one entry per band 0..{n_bands - 1} in order")
        if self.min_support < 1:
            raise ValueError(f"min_support must be >= 1, got {self.min_support!r}")

    @staticmethod
    def _best(candidates: list[EcoEntry]) -> EcoEntry | None:
        if not candidates:
            return None
        return min(candidates, key=lambda e: (e.ratio, -e.time_gap_s))

    def select(self, speed_kmh: float) -> EcoEntry:
        """The eco entry for a minute of mean leader speed ``speed_kmh`` [km/h] (rule: module docstring)."""
        band = band_of(speed_kmh)
        supported = [e for e in self.entries if e.n_minutes >= self.min_support and math.isfinite(e.ratio)]
        best = self._best([e for e in supported if e.band == band])
        if best is None:
            best = self._best([e for e in supported if abs(e.band - band) == 1])
        return best if best is not None else self.defaults[band]

    def with_candidates(self, candidates: Iterable[EcoEntry]) -> EcoLibrary:
        """A new library with ``candidates`` merged in (only plausible entries with ratio < 1.0 whose law is
        trusted, ``car_following.law_flag`` None: physical, stable, not oscillating, are kept).

        Candidates and existing entries of the same (source, band) are merged into one entry whose β and
        ratio are the minute-weighted means and whose support is the sum of minutes.
        """
        merged: dict[tuple[str, int], EcoEntry] = {(e.source, e.band): e for e in self.entries}
        for c in candidates:
            if refusal(c) is not None:
                continue
            n_c = max(c.n_minutes, 1)
            key = (c.source, c.band)
            old = merged.get(key)
            if old is None:
                merged[key] = replace(c, n_minutes=n_c)
                continue
            n = old.n_minutes + n_c
            beta = (np.array(old.beta) * old.n_minutes + np.array(c.beta) * n_c) / n
            time_gap_s, standstill_gap_m = car_following.implied_equilibrium(beta)
            merged[key] = EcoEntry(
                beta=tuple(beta),
                band=c.band,
                time_gap_s=time_gap_s,
                standstill_gap_m=max(standstill_gap_m, 0.0),
                source=c.source,
                ratio=(old.ratio * old.n_minutes + c.ratio * n_c) / n,
                n_minutes=n,
            )
        return replace(self, entries=tuple(merged.values()))

    def without_candidates(self, candidates: Iterable[EcoEntry]) -> EcoLibrary:
        """A new library with ``candidates`` taken out again: the inverse of :meth:`with_candidates` for
        candidates it merged (the same rule decides which), up to rounding: an entry's minute-weighted means
        lose their minutes, and an entry left with none is dropped."""
        merged: dict[tuple[str, int], EcoEntry] = {(e.source, e.band): e for e in self.entries}
        for c in candidates:
            old = merged.get((c.source, c.band))
            if old is None or refusal(c) is not None:
                continue
            n_c = max(c.n_minutes, 1)
            n = old.n_minutes - n_c
            if n <= 0:
                del merged[(c.source, c.band)]
                continue
            beta = (np.array(old.beta) * old.n_minutes - np.array(c.beta) * n_c) / n
            time_gap_s, standstill_gap_m = car_following.implied_equilibrium(beta)
            merged[(c.source, c.band)] = EcoEntry(
                beta=tuple(beta),
                band=c.band,
                time_gap_s=time_gap_s,
                standstill_gap_m=max(standstill_gap_m, 0.0),
                source=c.source,
                ratio=(old.ratio * old.n_minutes - c.ratio * n_c) / n,
                n_minutes=n,
            )
        return replace(self, entries=tuple(merged.values()))

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dictionary."""
        return {
            "fleet": self.fleet,
            "vehicle_class": self.vehicle_class,
            "min_support": self.min_support,
            "entries": [e.to_dict() for e in self.entries],
            "defaults": [e.to_dict() for e in self.defaults],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EcoLibrary:
        """Inverse of ``to_dict``."""
        kwargs: dict[str, Any] = {
            "entries": tuple(EcoEntry.from_dict(e) for e in d.get("entries", ())),
            "fleet": str(d.get("fleet", "")),
            "vehicle_class": str(d.get("vehicle_class", "")),
            "min_support": int(d.get("min_support", MIN_SUPPORT_MINUTES)),
        }
        if d.get("defaults"):
            kwargs["defaults"] = tuple(EcoEntry.from_dict(e) for e in d["defaults"])
        return cls(**kwargs)


DEFAULT_ECO_LIBRARY = EcoLibrary(fleet="", vehicle_class="default")
"""The built-in eco library: no learned entries, the physically motivated defaults in every band."""
