"""Test profiles: the validated schema of a load-simulation test, its compiled schedule,
loading, and presets."""

from core.profiles.loading import ProfileError, field_path, load_profile, profile_from_dict
from core.profiles.presets import PRESETS, VEHICLE_30T, preset, preset_names
from core.profiles.schedule import DisturbanceState, ProfileState
from core.profiles.schema import (
    DEFAULT_ADHESION,
    MAX_DELAY_SAMPLES,
    Adhesion,
    AdhesionChange,
    CommandDelay,
    ControlConfig,
    Disturbance,
    Limits,
    Segment,
    SensorBias,
    SoilSpec,
    SteeringConfig,
    TestProfile,
    TimeWindow,
    TorquePulse,
    VehicleSpec,
)

__all__ = [
    "DEFAULT_ADHESION",
    "MAX_DELAY_SAMPLES",
    "PRESETS",
    "VEHICLE_30T",
    "Adhesion",
    "AdhesionChange",
    "CommandDelay",
    "ControlConfig",
    "Disturbance",
    "DisturbanceState",
    "Limits",
    "ProfileError",
    "ProfileState",
    "Segment",
    "SensorBias",
    "SoilSpec",
    "SteeringConfig",
    "TestProfile",
    "TimeWindow",
    "TorquePulse",
    "VehicleSpec",
    "field_path",
    "load_profile",
    "preset",
    "preset_names",
    "profile_from_dict",
]
