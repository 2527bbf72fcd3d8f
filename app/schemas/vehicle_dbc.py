"""A vehicle's DBC: request and read models."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field

from app.services.vehicle_dbc import MAX_DBC_CHARS


class VehicleDbcPut(BaseModel):
    filename: str = Field(min_length=1, max_length=255, description="The file's name, e.g. `radar.dbc`.")
    dbc: str = Field(min_length=1, max_length=MAX_DBC_CHARS, description="The DBC file's text.")
    dbc_map: dict[str, str] = Field(
        default_factory=dict,
        description=(
            "Signal name -> canonical column, for signals whose own name and unit do not map (a signal named "
            "`road_grade` in deg, `altitude` in m, `gps_speed` in m/s maps by itself): "
            '`{"VehSpd": "speed_mps", "AccelerationY": "acc_mps2"}`.'
        ),
    )


class MappedSignal(BaseModel):
    frame_id: int = Field(description="The CAN identifier of the frame that carries it.")
    message: str = Field(description="The frame's name in the DBC.")
    signal: str = Field(description="The signal's name in the DBC.")
    unit: str = Field(description="Its unit in the DBC (converted to the column's SI unit).")
    column: str = Field(description="The canonical column it becomes (docs/nomenclature.md).")


class VehicleDbcRead(BaseModel):
    vehicle_id: int = Field(description="The vehicle.")
    filename: str = Field(description="The file's name as saved.")
    sha256: str = Field(description="SHA-256 of the file's text (UTF-8).")
    size_chars: int = Field(description="Length of the text [characters].")
    dbc_map: dict[str, str] = Field(description="The saved signal -> column map.")
    messages: int = Field(description="Frames the DBC defines.")
    mapped: list[MappedSignal] = Field(
        description="The signals every later CAN upload of the vehicle reads as canonical columns."
    )
    created_at: datetime = Field(description="When a DBC was first saved for the vehicle (UTC).")
    updated_at: datetime = Field(description="When it was last replaced (UTC).")
