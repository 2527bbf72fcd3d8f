"""The demo fleet: idempotent set-up of "Demo Fleet" and the trace files its vehicles upload.

Re-running keeps the same fleet, vehicles, drivers and admin user; it resets the admin's password (and
any lockout), signs the admin's browser sessions out, and replaces the demo tokens (old ones are revoked),
so what is printed always works.
"""

from __future__ import annotations

import io
import logging
import os
import secrets
from dataclasses import dataclass
from datetime import UTC, date, datetime, time, timedelta
from pathlib import Path

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.models import Driver, Fleet, Trip, User, Vehicle
from app.services import sessions, tenancy
from app.services.security import hash_password

log = logging.getLogger(__name__)

DEMO_FLEET = "Demo Fleet"
DEMO_ADMIN = "admin@demo.ecoleaf"
DEMO_VEHICLES = (
    ("Multipla 1.9 JTD", "diesel_mpv"),
    ("Compact 1.4", "petrol_compact"),
    ("Volvo V40 D2", "diesel_mpv"),
    ("CANedge car 1.4 turbo", "petrol_compact"),
)
"""(name, profile) of the demo's vehicles: the synthetic drivers' diesel MPV (0) and petrol compact (1), and the two
real cars whose public logs ship in ``data/samples`` (:data:`REAL_CARS`), each on its nearest profile and
calibrated from its own logs by the demo."""


@dataclass(frozen=True)
class RealCar:
    """A real car of the demo: its vehicle (index into :data:`DEMO_VEHICLES`), its driver's name, its logs (a glob
    under :func:`sample_data_dir`), the hour of the day [h, UTC] its drives start, and the DBC (under the sample
    data) its CAN logs are read with."""

    vehicle_index: int
    driver: str
    logs: str
    hour: float
    dbc: str | None = None


#: the real cars, in the order their logs are uploaded: the CANedge captures are a turbocharged petrol car's (their
#: manifold pressure falls to 23 kPa on a closed throttle: data/samples/obd-can-capture/README.md), on the petrol
#: profile, whose displacement lets their fuel be estimated from manifold pressure, read with the logger's DBC
#: (its GNSS frames give the road's grade); the Car Scanner drives are a diesel Volvo D2's, with a fuel rate
REAL_CARS = (
    RealCar(3, "CANedge test driver", "obd-can-capture/*.log", 9.5, "obd-can-capture/canedge_gnss_imu.dbc"),
    RealCar(2, "Volvo V40 commuter", "carscanner-volvo-v40/*.csv", 7.5),
)
REAL_VEHICLES = tuple(sorted(c.vehicle_index for c in REAL_CARS))


@dataclass(frozen=True)
class DemoDriver:
    """A demo driver: name, driving style (a level from 0 = the eco-driver's own ACC to 1 = harsh, see
    :func:`style_options`) and the demo vehicle (index) they drive."""

    name: str
    style: str
    level: float
    vehicle_index: int


#: 13 drivers: eco-like, normal and harsh, on the diesel MPV (0) and the petrol compact (1)
DEMO_ROSTER = (
    DemoDriver("Anna Rossi", "eco", 0.0, 0),
    DemoDriver("Marco Bianchi", "normal", 0.25, 1),
    DemoDriver("Giulia Esposito", "harsh", 0.8, 0),
    DemoDriver("Luca Romano", "eco", 0.0, 1),
    DemoDriver("Sara Colombo", "eco", 0.05, 0),
    DemoDriver("Paolo Ricci", "eco", 0.1, 1),
    DemoDriver("Elena Marino", "normal", 0.3, 0),
    DemoDriver("Davide Greco", "normal", 0.35, 1),
    DemoDriver("Chiara Bruno", "normal", 0.4, 0),
    DemoDriver("Matteo Gallo", "normal", 0.45, 1),
    DemoDriver("Simone Conti", "harsh", 0.85, 1),
    DemoDriver("Federica De Luca", "harsh", 1.0, 0),
    DemoDriver("Andrea Costa", "harsh", 0.9, 1),
)
DEMO_DRIVERS = tuple(d.name for d in DEMO_ROSTER) + tuple(c.driver for c in REAL_CARS)
"""Every demo driver's name: :data:`DEMO_ROSTER`'s, then the real cars' (a driver index is into this)."""


@dataclass(frozen=True)
class DemoFleet:
    fleet_id: int
    vehicle_ids: list[int]
    driver_ids: list[int]
    admin_email: str
    admin_password: str
    admin_token: str
    vehicle_tokens: list[str]
    stale_real_trips: int = 0
    """Trips of the real logs that an earlier demo (before the real cars were vehicles of their own) put on the
    synthetic vehicles: kept (nothing uploaded is deleted), and said when the demo starts."""


@dataclass(frozen=True)
class DemoFile:
    """One trace to upload: its bytes, file name, which demo vehicle (index) sends it, which demo driver
    (index into :data:`DEMO_ROSTER`) drove it, and when it started (the upload's ``started_at``)."""

    filename: str
    data: bytes
    vehicle_index: int
    driver_index: int = 0
    started_at: datetime | None = None


def seed_demo_fleet(session: Session) -> DemoFleet:
    """Create (or find) the demo fleet and issue fresh credentials."""
    fleet = session.scalars(select(Fleet).where(Fleet.name == DEMO_FLEET)).first()
    if fleet is None:
        fleet = tenancy.create_fleet(session, DEMO_FLEET)
    vehicles = []
    for name, profile in DEMO_VEHICLES:
        vehicle = session.scalars(
            select(Vehicle).where(Vehicle.fleet_id == fleet.id, Vehicle.name == name)
        ).first()
        vehicles.append(vehicle or tenancy.create_vehicle(session, fleet, name, profile=profile))
    drivers = []
    for name in DEMO_DRIVERS:
        driver = session.scalars(
            select(Driver).where(Driver.fleet_id == fleet.id, Driver.name == name)
        ).first()
        drivers.append(driver or tenancy.create_driver(session, fleet, name))
    password = secrets.token_urlsafe(12)
    admin = session.scalars(select(User).where(User.email == DEMO_ADMIN)).first()
    if admin is None:
        admin = tenancy.create_user(session, fleet, DEMO_ADMIN, "admin", password=password)
    else:
        admin.password_hash = hash_password(password)
        admin.failed_logins, admin.locked_until = 0, None
        sessions.revoke_user_sessions(session, admin)
    tenancy.revoke_tokens(session, user=admin)
    admin_token = tenancy.create_token(session, user=admin).plaintext
    vehicle_tokens = []
    for vehicle in vehicles:
        tenancy.revoke_tokens(session, vehicle=vehicle)
        vehicle_tokens.append(tenancy.create_token(session, vehicle=vehicle).plaintext)
    session.flush()
    stale = session.scalar(
        select(func.count())
        .select_from(Trip)
        .where(
            Trip.vehicle_id.in_([v.id for k, v in enumerate(vehicles) if k not in REAL_VEHICLES]),
            Trip.idempotency_key.like("demo-%"),
            Trip.idempotency_key.not_like("demo-demo-%"),  # the synthetic files' names begin with "demo-"
        )
    )
    return DemoFleet(
        fleet_id=fleet.id,
        vehicle_ids=[v.id for v in vehicles],
        driver_ids=[d.id for d in drivers],
        admin_email=DEMO_ADMIN,
        admin_password=password,
        admin_token=admin_token,
        vehicle_tokens=vehicle_tokens,
        stale_real_trips=stale or 0,
    )


def sample_data_dir() -> Path:
    """``ECOLEAF_DEMO_DATA`` or the repository's ``data/samples`` (the real public logs, with their licences)."""
    configured = os.environ.get("ECOLEAF_DEMO_DATA")
    if configured:
        return Path(configured)
    return Path(__file__).resolve().parents[2] / "data" / "samples"


DEMO_ROADS = ("highway", "rural", "urban")
TRIPS_PER_DRIVER = 4
DEMO_DAYS = 28
"""Every demo driver drives :data:`TRIPS_PER_DRIVER` trips, one a week, over the :data:`DEMO_DAYS` days before
the day the demo's files were first made."""


@dataclass(frozen=True)
class SyntheticTrip:
    """A seeded synthetic trip of the demo: its file, road, seed, driver (index), length [s], and the day
    before the demo's first run [days] and hour [h, UTC] it starts."""

    filename: str
    road: str
    seed: int
    driver_index: int
    duration_s: float
    days_before: int
    hour: float


def _synthetic_plan() -> tuple[SyntheticTrip, ...]:
    plan = []
    for k, driver in enumerate(DEMO_ROSTER):
        slug = driver.name.lower().replace(" ", "-")
        for j in range(TRIPS_PER_DRIVER):
            road = DEMO_ROADS[(k + j) % len(DEMO_ROADS)]
            plan.append(
                SyntheticTrip(
                    filename=f"demo-{slug}-{j + 1}-{road}.csv",
                    road=road,
                    seed=1000 + 10 * k + j,
                    driver_index=k,
                    duration_s=480.0 + 60.0 * ((3 * k + j) % 6),
                    days_before=DEMO_DAYS - 1 - (7 * j + (k + 3 * j) % 7),
                    hour=6.5 + (k * 7 + j * 3) % 12,
                )
            )
    return tuple(plan)


SYNTHETIC_TRIPS = _synthetic_plan()
"""Every synthetic demo trip: 13 drivers × 4 trips on highway, rural and urban roads (about 50)."""

STYLE_LEVELS = {"eco": 0.0, "normal": 0.35, "harsh": 1.0}


def style_options(level: float) -> dict:
    """``make_trip`` options of a driving style ``level`` in [0, 1]: 0 is the eco-driver itself (its ACC and
    limits, no fuel random effects, green leaves), 1 the harsh driver (0.7 s time gap, stiff gap gain,
    −6/+3.5 m/s² and 15 m/s³, random slopes on acceleration and pedal of +1.6 and +1.4 SD of the thesis's Table 8:
    the eco-driver keeps only the driver's random intercept, so this style costs fuel; yellow and red leaves);
    in between, everything is interpolated linearly."""
    import numpy as np

    from app.engine import car_following
    from app.engine import eco_library as el

    if not 0.0 <= level <= 1.0:
        raise ValueError(f"level must be in [0, 1], got {level!r}")
    if level == 0.0:
        return {}

    def lerp(eco: float, harsh: float) -> float:
        return eco + (harsh - eco) * level

    return {
        "beta": el.eco_beta_for(
            lerp(2.0, 0.7), lerp(3.0, 2.0), k_gap_per_s2=lerp(0.07, 0.8), k_speed_per_s=lerp(0.45, 0.1)
        ),
        "limits": car_following.AccLimits(
            a_min_mps2=lerp(-3.0, -6.0), a_max_mps2=lerp(1.5, 3.5), jerk_max_mps3=lerp(2.5, 15.0)
        ),
        "random_effects": level * np.array([0.5, 15.0, 0.1]),
    }


#: where the demo's GPS tracks start: a depot near Naples [deg]
DEPOT_LAT_LON = (40.8518, 14.2681)
#: (length of a stretch of constant curvature [m], largest curvature [1/m], share of straight stretches)
_ROAD_BENDS = {
    "highway": (900.0, 1 / 2500.0, 0.5),
    "rural": (350.0, 1 / 300.0, 0.3),
    "urban": (120.0, 1 / 40.0, 0.6),
}


def add_gps_track(trace, road: str, rng) -> None:
    """Add ``lat_deg``/``lon_deg`` to a synthetic trace: the distance driven laid along a seeded road of bends
    (stretches of constant curvature) from near :data:`DEPOT_LAT_LON` (spherical earth, 6371 km)."""
    import numpy as np

    t = trace.index.to_numpy(dtype=float)
    ds = trace["speed_mps"].to_numpy(dtype=float) * np.gradient(t)
    s = np.cumsum(ds)
    stretch_m, k_max, straight = _ROAD_BENDS[road]
    n = int(s[-1] // stretch_m) + 1
    curvature = rng.uniform(-k_max, k_max, n) * (rng.random(n) >= straight)
    heading = rng.uniform(0.0, 2.0 * np.pi) + np.cumsum(curvature[(s // stretch_m).astype(int)] * ds)
    east, north = np.cumsum(ds * np.cos(heading)), np.cumsum(ds * np.sin(heading))
    lat0 = DEPOT_LAT_LON[0] + rng.uniform(-0.05, 0.05)
    lon0 = DEPOT_LAT_LON[1] + rng.uniform(-0.05, 0.05)
    metres_per_deg = 6_371_000.0 * np.pi / 180.0
    trace["lat_deg"] = np.round(lat0 + north / metres_per_deg, 6)
    trace["lon_deg"] = np.round(lon0 + east / (metres_per_deg * np.cos(np.radians(lat0))), 6)


def _synthetic_trace(
    road: str, seed: int, style: str | float, *, profile: str | None = None, duration_s: float = 600.0
):
    """A seeded synthetic trip of a driving style (a name of :data:`STYLE_LEVELS` or a level, see
    :func:`style_options`) with a GPS track; the diesel MPV's unless ``profile`` names another."""
    import numpy as np

    from app.engine.synth.traffic import make_trip

    level = STYLE_LEVELS[style] if isinstance(style, str) else float(style)
    rng = np.random.default_rng(seed)
    trace, _truth = make_trip(
        road, duration_s, profile=profile or DEMO_VEHICLES[0][1], rng=rng, **style_options(level)
    )
    add_gps_track(trace, road, rng)
    return trace


def demo_anchor(cache_dir: Path, today: date | None = None) -> date:
    """The day the demo's trips count back from: the day of its first run (``today``, default the current UTC
    date), kept in ``cache_dir/first-run.txt`` so that a re-run dates them as before."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    anchor_file = cache_dir / "first-run.txt"
    if anchor_file.exists():
        return date.fromisoformat(anchor_file.read_text().strip())
    anchor = today or datetime.now(UTC).date()
    anchor_file.write_text(anchor.isoformat() + "\n")
    return anchor


def synthetic_files(cache_dir: Path, *, today: date | None = None) -> list[DemoFile]:
    """Seeded synthetic car-following trips (:data:`SYNTHETIC_TRIPS`) from the engine's traffic generator.

    They are generated once into ``cache_dir`` and re-read on later runs, so a re-run uploads the same
    bytes (and is answered 200) even after the generator changed. Their start times count back from the day
    of the first run (``today``, default the current UTC date), kept in ``cache_dir/first-run.txt``.
    """
    midnight = datetime.combine(demo_anchor(cache_dir, today), time(0, 0), tzinfo=UTC)
    files = []
    for trip in SYNTHETIC_TRIPS:
        driver = DEMO_ROSTER[trip.driver_index]
        path = cache_dir / trip.filename
        if not path.exists():
            trace = _synthetic_trace(
                trip.road,
                trip.seed,
                driver.level,
                profile=DEMO_VEHICLES[driver.vehicle_index][1],
                duration_s=trip.duration_s,
            )
            buffer = io.StringIO()
            trace.to_csv(buffer, index_label="t_s", float_format="%.9g")
            path.write_text(buffer.getvalue())
        started_at = midnight - timedelta(days=trip.days_before) + timedelta(hours=trip.hour)
        files.append(
            DemoFile(path.name, path.read_bytes(), driver.vehicle_index, trip.driver_index, started_at)
        )
    return files


def demo_dbcs(data_dir: Path | None = None) -> list[tuple[int, str, str]]:
    """(vehicle index, file name, DBC text) of each real car's DBC found under :func:`sample_data_dir`."""
    root = data_dir or sample_data_dir()
    return [
        (c.vehicle_index, (root / c.dbc).name, (root / c.dbc).read_text())
        for c in REAL_CARS
        if c.dbc is not None and (root / c.dbc).is_file()
    ]


def demo_files(cache_dir: Path, *, data_dir: Path | None = None, synthetic: bool = True) -> list[DemoFile]:
    """The real sample logs (:func:`sample_data_dir`) of :data:`REAL_CARS`, each car a vehicle of its own driven by
    its own driver, plus, optionally, the synthetic trips."""
    root = data_dir or sample_data_dir()
    midnight = datetime.combine(demo_anchor(cache_dir), time(0, 0), tzinfo=UTC)
    files: list[DemoFile] = []
    for k, car in enumerate(REAL_CARS):
        driver_index = len(DEMO_ROSTER) + k
        for i, path in enumerate(sorted(root.glob(car.logs))):
            started_at = midnight - timedelta(days=1 + 3 * i, hours=24 - car.hour)
            files.append(DemoFile(path.name, path.read_bytes(), car.vehicle_index, driver_index, started_at))
    if not files:
        log.warning("no real demo data under %s", root)
    if synthetic:
        files.extend(synthetic_files(cache_dir))
    return files
