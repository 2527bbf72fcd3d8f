"""SQLAlchemy 2 typed ORM tables, one module per aggregate; importing this package registers them all."""

from app.models.acc import AccCalibration, EcoLibraryEntry
from app.models.base import Base, UtcDateTime, utcnow
from app.models.fuel_model import DriverEffects, DriverStats, DriverTripStats, FuelModelVersion
from app.models.job import JOB_STATUSES, SCORING_KINDS, Job
from app.models.pems import PemsValidation
from app.models.stream import LIVE_EVENT_KINDS, LiveEvent, StreamSample
from app.models.tenancy import (
    ROLES,
    ApiToken,
    ColumnMapping,
    Driver,
    Fleet,
    User,
    UserSession,
    Vehicle,
    VehicleDbc,
)
from app.models.trip import LEAVES, TRIP_STATUSES, MinuteScore, Trip
from app.models.vehicle_calibration import (
    CALIBRATION_STATUSES,
    VehicleCalibrationJob,
    VehicleCalibrationVersion,
    VehicleTripCalibrationStats,
)

__all__ = [
    "CALIBRATION_STATUSES",
    "JOB_STATUSES",
    "LEAVES",
    "LIVE_EVENT_KINDS",
    "ROLES",
    "SCORING_KINDS",
    "TRIP_STATUSES",
    "AccCalibration",
    "ApiToken",
    "Base",
    "ColumnMapping",
    "Driver",
    "DriverEffects",
    "DriverStats",
    "DriverTripStats",
    "EcoLibraryEntry",
    "Fleet",
    "FuelModelVersion",
    "Job",
    "LiveEvent",
    "MinuteScore",
    "PemsValidation",
    "StreamSample",
    "Trip",
    "User",
    "UserSession",
    "UtcDateTime",
    "Vehicle",
    "VehicleCalibrationJob",
    "VehicleCalibrationVersion",
    "VehicleDbc",
    "VehicleTripCalibrationStats",
    "utcnow",
]
