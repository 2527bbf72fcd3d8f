"""Fleet, vehicle and driver read models."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, ConfigDict, Field


class FleetRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int = Field(description="Fleet id.")
    name: str = Field(description="Fleet name (unique).")
    created_at: datetime = Field(description="When the fleet was created (UTC).")


class MeRead(BaseModel):
    """The caller and their fleet."""

    kind: str = Field(description='"user" or "vehicle": who owns the token.')
    role: str | None = Field(
        description="Role of a user token: admin, manager, viewer or driver; null for vehicles."
    )
    user_id: int | None = Field(description="Id of the user owning the token, if a user.")
    vehicle_id: int | None = Field(description="Id of the vehicle owning the token, if a vehicle.")
    driver_id: int | None = Field(description="Driver record of a user with role driver.")
    fleet: FleetRead = Field(description="The one fleet this token can see.")


class VehicleRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int = Field(description="Vehicle id (use it for uploads by user tokens and for trip filters).")
    fleet_id: int = Field(description="Owning fleet.")
    name: str = Field(description="Vehicle name, unique within the fleet.")
    profile: str = Field(
        description="Vehicle-dynamics profile used by the eco-driver simulation, e.g. diesel_mpv."
    )
    vehicle_class: str = Field(description="Class whose eco library entries this vehicle shares.")
    created_at: datetime = Field(description="When the vehicle was registered (UTC).")


class VehicleList(BaseModel):
    items: list[VehicleRead] = Field(description="One page of vehicles, by id.")
    total: int = Field(description="Number of vehicles visible to the caller.")


class DriverRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int = Field(description="Driver id (pass it as driver_id when uploading a trip).")
    fleet_id: int = Field(description="Owning fleet.")
    name: str = Field(description="Driver name, unique within the fleet.")
    created_at: datetime = Field(description="When the driver was registered (UTC).")


class DriverList(BaseModel):
    items: list[DriverRead] = Field(description="One page of drivers, by id.")
    total: int = Field(description="Number of drivers visible to the caller.")
