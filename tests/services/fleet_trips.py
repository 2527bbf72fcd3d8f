"""A synthetic fleet for fuel-model fits: seeded car-following trips of drivers with known fuel random effects,
uploaded through the trips service; and the fuel-model rows of those bytes built independently of the fit job."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

import numpy as np
import pandas as pd

from app.db import unit_of_work
from app.engine import signals, vehicle
from app.engine.synth.panel import THESIS_42
from app.engine.synth.traffic import make_trip, write_canonical_csv
from app.ingest import read_trace
from app.models import Driver, Vehicle
from app.models import Fleet as FleetRow
from app.services import tenancy
from app.services.trips import Storage, accept_upload, vehicle_ingest_options

#: first trip start; trip i starts i days later
T0 = datetime(2026, 3, 2, 7, 0, tzinfo=UTC)


def synthetic_trips(tmp_dir, n_drivers: int, *, duration_s: float = 150.0, seed: int = 7) -> list[bytes]:
    """Canonical CSV bytes of one rural trip per driver; driver i's fuel random effects are drawn from the
    thesis's Table 5 SDs (intercept, acc, GasPedal)."""
    rng = np.random.default_rng(seed)
    sd = [THESIS_42["random_sd"][t] for t in ("(Intercept)", "acc", "GasPedal")]
    out = []
    for i in range(n_drivers):
        b = rng.normal(0.0, sd)
        trace, _ = make_trip("rural", duration_s, rng=np.random.default_rng(seed * 100 + i), random_effects=b)
        out.append(write_canonical_csv(trace, tmp_dir / f"d{i}.csv").read_bytes())
    return out


@dataclass(frozen=True)
class Fleet:
    fleet_id: int
    vehicle_id: int
    driver_ids: tuple[int, ...]
    trip_ids: tuple[int, ...]
    data: tuple[bytes, ...]


def upload_fleet(session_factory, storage: Storage, tenant, trips: list[bytes], prefix: str = "fit") -> Fleet:
    """One driver per trip (the tenant's two drivers, then new ones), all on the tenant's van; trip i starts
    ``T0 + i days``. Committed; the score jobs stay queued."""
    with unit_of_work(session_factory) as session:
        car = session.get(Vehicle, tenant.vehicle_id)
        fleet = session.get(FleetRow, car.fleet_id)
        drivers = [session.get(Driver, tenant.driver_id), session.get(Driver, tenant.other_driver_id)]
        while len(drivers) < len(trips):
            drivers.append(tenancy.create_driver(session, fleet, f"{prefix} driver {len(drivers)}"))
        trip_ids = []
        for i, (data, driver) in enumerate(zip(trips, drivers, strict=False)):
            result = accept_upload(
                session,
                storage,
                vehicle=car,
                data=data,
                filename=f"{prefix}{i}.csv",
                driver=driver,
                started_at=T0 + timedelta(days=i),
            )
            trip_ids.append(result.trip.id)
        return Fleet(
            fleet.id, car.id, tuple(d.id for d in drivers[: len(trips)]), tuple(trip_ids), tuple(trips)
        )


def fuel_rows(fleet: Fleet, profile_name: str = "diesel_mpv") -> pd.DataFrame:
    """The fuel-model rows of the fleet's trips made here from the uploaded bytes (trip-id order), with
    ``driver = "driver:<id>"`` and ``litres_per_fm`` [l per mg/injection of a 1 s row] by eq. 34."""
    profile = vehicle.load_profile(profile_name)
    options = vehicle_ingest_options(Vehicle(profile=profile_name))
    frames = []
    for trip_id, driver_id, data in sorted(zip(fleet.trip_ids, fleet.driver_ids, fleet.data, strict=True)):
        trace = read_trace(data, "t.csv", options=options).data
        ds = signals.build_fuel_dataset(
            trace,
            cylinders=profile.cylinders,
            fuel_density_g_per_l=profile.fuel_density_g_per_l,
            driver=f"driver:{driver_id}",
        )
        rpm = ds.data["RPM"].to_numpy()
        rate = signals.fuel_rate_lps_from_fm(
            np.ones_like(rpm), rpm, profile.cylinders, profile.fuel_density_g_per_l
        )
        frames.append(ds.data.assign(trip_id=trip_id, litres_per_fm=rate))
    return pd.concat(frames, ignore_index=True)
