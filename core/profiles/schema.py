"""The test-profile schema: a validated, frozen description of one load-simulation test.

Units. A field without a unit suffix is SI (s, m, m/s, m/s², 1/m, N·m, kg, rad/s). The only
non-SI fields carry their unit in the name: angles a test engineer types are in degrees
(``slope_deg``, ``heading_deg``, ``steering_wheel_angle_deg``, ``free_travel_deg``,
``max_angle_deg``), loop rates in Hz (``_hz``), response time in ms (``_ms``), relative errors in
percent (``_pct``). Code reads the converted SI accessors (``Segment.slope`` in rad, ...) or
``TestProfile.state_at`` which is all SI.

Validation collects every error it can with its field path (``segments.1.start``): cross-field
checks run as field validators against the fields validated before them, and a list whose items
fail still has its valid items cross-checked, so independent mistakes are all reported at once.

One piece, though long: the models' cross-field checks refer to each other's fields (a
curvature against the vehicle's gauge, a pulse against the motor's torque), so they stay in
one module where those references can be read together.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Sequence
from functools import cached_property
from typing import Annotated, Any, ClassVar, Literal, NoReturn, Self

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    TypeAdapter,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from core.pair import Pair
from core.params import (
    MAX_NAME_LENGTH,
    PAPER_SOIL,
    PAPER_VEHICLE,
    SOIL_POSITIVE,
    SOIL_RANGES,
    VEHICLE_RANGES,
    Bounds,
    G,
    SoilParams,
    VehicleParams,
)
from core.profiles.schedule import (
    DisturbanceState,
    HeadingMode,
    ProfileState,
    Schedule,
    compile_schedule,
)
from core.steering_input import SteeringMap

TIME_TOLERANCE = 1e-9  # s; segment boundaries closer than this count as equal
MAX_DELAY_SAMPLES = 1000  # length of the lower layer's command delay buffer, in samples
MAX_SLOPE_DEG = 45.0
MAX_ADHESION = 1.5  # same ceiling as SoilParams.E1: higher is a typo, not a ground
DEFAULT_ADHESION = 0.8  # firm dry ground (on the paper's soil, E1 = 0.44 binds first)
# The plausibility envelope of a profile (the reasons: docs/test-runs.md, "Plausible ranges")
MAX_SPEED = 25.0  # m/s (90 km/h): beyond any tracked vehicle
MAX_ACCELERATION = MAX_ADHESION * G  # m/s²: more than the best grip can give
MAX_DURATION = 86_400.0  # s: one day
UPPER_RATE_HZ: Bounds = (10.0, 1000.0)
LOWER_RATE_HZ: Bounds = (100.0, 10_000.0)
MAX_MOTOR_TORQUE = 100_000.0  # N·m at the sprocket: the largest load motor of a bench
MAX_HEADING_DEG = 360.0
MAX_STEERING_WHEEL_DEG = 1080.0  # three turns each way
MAX_YAW_RATE = 5.0  # rad/s: a pivot turn of a small vehicle
MAX_DESCRIPTION_LENGTH = 10_000  # characters
MAX_CURVATURE = 2.0 / VEHICLE_RANGES["track_gauge"][0]  # 1/m: 2/B of the narrowest vehicle

Side = Literal["left", "right"]
LineError = dict[str, Any]

# ---------------------------------------------------------------------------------------------
# error plumbing: validators raise ValidationError with nested locations, pydantic merges them


def _line_error(loc: Sequence[str | int], message: str, value: Any) -> LineError:
    return {"type": PydanticCustomError("profile", message), "loc": tuple(loc), "input": value}


def _raise(errors: Sequence[LineError]) -> NoReturn:
    raise ValidationError.from_exception_data("TestProfile", list(errors))


def _relayed(exc: ValidationError) -> list[LineError]:
    """The errors of ``exc`` as line errors again (so they can be raised with our own)."""
    return [_line_error(err["loc"], err["msg"], err.get("input")) for err in exc.errors()]


def _valid_items(adapter: TypeAdapter[Any], value: Any) -> list[tuple[int, Any]]:
    """(index, validated item) for each item of a raw list that is valid on its own."""
    if not isinstance(value, (list, tuple)):
        return []
    valid = []
    for index, item in enumerate(value):
        try:
            valid.append((index, adapter.validate_python(item)))
        except ValidationError:
            continue  # its own errors are already reported by the list validation
    return valid


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    def replace(self, **changes: Any) -> Self:
        """A validated copy with some fields changed (``model_copy`` would skip validation)."""
        return type(self).model_validate({**self.model_dump(), **changes})


Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
AdhesionValue = Annotated[float, Field(ge=0, le=MAX_ADHESION)]
Time = Annotated[float, Field(ge=0, le=MAX_DURATION)]  # s, a point in the test
Span = Annotated[float, Field(gt=0, le=MAX_DURATION)]  # s, a duration or an end
Speed = Annotated[float, Field(ge=0, le=MAX_SPEED)]  # m/s
Name = Annotated[str, Field(min_length=1, max_length=MAX_NAME_LENGTH)]


def _within(bounds: Bounds, *, positive: bool = False) -> Any:
    """A pydantic Field for (low, high), low excluded when ``positive`` (low is then 0)."""
    low, high = bounds
    return Field(gt=low, le=high) if positive else Field(ge=low, le=high)


def _vehicle(name: str) -> Any:
    return _within(VEHICLE_RANGES[name])


def _soil(name: str) -> Any:
    return _within(SOIL_RANGES[name], positive=name in SOIL_POSITIVE)


def _up_to(high: float, *, positive: bool = False) -> Any:
    return _within((0.0, high), positive=positive)


def _symmetric(limit: float) -> Any:
    return Field(ge=-limit, le=limit)

# ---------------------------------------------------------------------------------------------
# vehicle, soil, steering map


class VehicleSpec(_Frozen):
    """The vehicle under test, SI (see ``core.params.VehicleParams``).

    The six geometry fields are required when a ``vehicle`` block is given: silently mixing a
    user's vehicle with the paper's would make a plausible-looking but wrong test.
    """

    mass: Annotated[float, _vehicle("mass")]
    track_gauge: Annotated[float, _vehicle("track_gauge")]
    sprocket_radius: Annotated[float, _vehicle("sprocket_radius")]
    cg_height: Annotated[float, _vehicle("cg_height")]
    contact_length: Annotated[float, _vehicle("contact_length")]
    track_width: Annotated[float, _vehicle("track_width")]
    # None → m(L² + B²)/12; else within YAW_INERTIA_FACTOR of that (VehicleParams checks)
    yaw_inertia: Positive | None = None
    drag_coefficient: Annotated[float, _vehicle("drag_coefficient")] = 1.0
    frontal_area: Annotated[float, _vehicle("frontal_area")] = 8.0
    air_density: Annotated[float, _vehicle("air_density")] = 1.225
    track_mass: Annotated[float, _vehicle("track_mass")] = 2000.0
    rotating_inertia: Annotated[float, _vehicle("rotating_inertia")] = 60.0

    _params: VehicleParams = PrivateAttr()

    @model_validator(mode="after")
    def _check_with_params(self) -> Self:
        # VehicleParams owns the cross-field rules; its "field: message" errors are put back
        # on that field's path.
        try:
            self._params = VehicleParams(**self.model_dump())
        except ValueError as exc:
            field, _, message = str(exc).partition(": ")
            loc = (field,) if field in type(self).model_fields else ()
            _raise([_line_error(loc, message if loc else str(exc), getattr(self, field, None))])
        return self

    def to_params(self) -> VehicleParams:
        return self._params

    @classmethod
    def from_params(cls, params: VehicleParams) -> VehicleSpec:
        return cls(**{name: getattr(params, name) for name in cls.model_fields})


def _paper_vehicle() -> VehicleSpec:
    # yaw_inertia left None so the box default stays tied to the geometry
    return VehicleSpec.from_params(PAPER_VEHICLE).replace(yaw_inertia=None)


class SoilSpec(_Frozen):
    """Bekker parameters (k_c N/m^(n+1), k_phi N/m^(n+2), n) and Eq. 28's E1, E2."""

    k_c: Annotated[float, _soil("k_c")]
    k_phi: Annotated[float, _soil("k_phi")]
    n: Annotated[float, _soil("n")]
    E1: Annotated[float, _soil("E1")]
    E2: Annotated[float, _soil("E2")]
    name: Annotated[str, Field(max_length=MAX_NAME_LENGTH)] = ""

    _params: SoilParams = PrivateAttr()

    def model_post_init(self, context: Any, /) -> None:
        self._params = SoilParams(**self.model_dump())

    def to_params(self) -> SoilParams:
        return self._params

    @property
    def max_slope_deg(self) -> float:
        """Steepest slope whose downhill pull the peak friction E1 can hold (atan E1)."""
        return math.degrees(math.atan(self.E1))


class SteeringConfig(_Frozen):
    """The steering-wheel map of Eq. 49. Defaults are assumptions (the paper gives none):
    3° free play, ±120° end stop, 0.5 rad/s at full lock (as ``core.steering_input``)."""

    free_travel_deg: NonNegative = 3.0
    max_angle_deg: Annotated[float, _up_to(MAX_STEERING_WHEEL_DEG, positive=True)] = 120.0
    max_yaw_rate: Annotated[float, _up_to(MAX_YAW_RATE, positive=True)] = 0.5  # rad/s

    @model_validator(mode="after")
    def _check_order(self) -> Self:
        if self.free_travel_deg >= self.max_angle_deg:
            message = f"must be smaller than max_angle_deg ({self.max_angle_deg}°)"
            _raise([_line_error(("free_travel_deg",), message, self.free_travel_deg)])
        return self

    @property
    def free_travel(self) -> float:
        return math.radians(self.free_travel_deg)

    @property
    def max_angle(self) -> float:
        return math.radians(self.max_angle_deg)

    def to_map(self) -> SteeringMap:
        return SteeringMap(self.free_travel, self.max_angle, self.max_yaw_rate)


# ---------------------------------------------------------------------------------------------
# control options and pass/fail limits


class ControlConfig(_Frozen):
    """Upper/lower layer options. The tracking gains are those of core.control's speed tracker
    (see SpeedTrackingGains for why these values): tracking_reach_time in s, tracking_kp in N·m
    per rad/s on top of the feedforward's J_b/reach_time, tracking_ki in N·m per rad,
    bench_inertia the J_b (kg·m², at the sprocket) the controllers assume, max_torque the load
    motor's limit per side at the sprocket (N·m)."""

    cross_coupling: bool = True
    ccc_kp: Annotated[float, _up_to(100.0)] = 2.2  # Eq. 51: C_cross(s) = (2.2 s + 15)/s
    ccc_ki: Annotated[float, _up_to(1000.0)] = 15.0  # Eq. 51, 1/s
    mode: Literal["speed", "torque"] = "speed"
    upper_rate_hz: Annotated[float, _within(UPPER_RATE_HZ)] = 100.0
    lower_rate_hz: Annotated[float, _within(LOWER_RATE_HZ)] = 1000.0
    tracking_reach_time: Annotated[float, _within((0.001, 10.0))] = 0.025
    tracking_kp: Annotated[float, _up_to(1e6)] = 0.0
    tracking_ki: Annotated[float, _up_to(1e7)] = 500.0
    dob_cutoff_hz: Annotated[float, _up_to(1000.0, positive=True)] = 1.0
    bench_inertia: Annotated[float, _within((0.1, 10_000.0))] = 40.0
    max_torque: Annotated[float, _up_to(MAX_MOTOR_TORQUE, positive=True)] = 30000.0

    @model_validator(mode="after")
    def _check_rates(self) -> Self:
        errors = []
        ratio = self.lower_rate_hz / self.upper_rate_hz
        if ratio < 1 - TIME_TOLERANCE or abs(ratio - round(ratio)) > 1e-9 * ratio:
            message = (
                f"must divide lower_rate_hz ({self.lower_rate_hz} Hz) a whole number of times "
                f"(each upper step runs whole lower steps), got {self.upper_rate_hz} Hz"
            )
            errors.append(_line_error(("upper_rate_hz",), message, self.upper_rate_hz))
        nyquist = self.lower_rate_hz / 2
        if self.dob_cutoff_hz >= nyquist:
            message = f"must be below the lower loop's Nyquist rate ({nyquist} Hz)"
            errors.append(_line_error(("dob_cutoff_hz",), message, self.dob_cutoff_hz))
        if errors:
            _raise(errors)
        return self

    @property
    def upper_period(self) -> float:
        return 1.0 / self.upper_rate_hz

    @property
    def lower_period(self) -> float:
        return 1.0 / self.lower_rate_hz

    @property
    def lower_steps_per_upper(self) -> int:
        return round(self.lower_rate_hz / self.upper_rate_hz)

    @property
    def max_delay(self) -> float:
        """Longest command delay (s) the lower layer's buffer holds: MAX_DELAY_SAMPLES samples."""
        return MAX_DELAY_SAMPLES / self.lower_rate_hz


SyncErrorLimit = Annotated[float, _up_to(100.0, positive=True)] | None  # rad/s
PercentLimit = Annotated[float, _up_to(100.0, positive=True)] | None
TimeLimitMs = Annotated[float, _up_to(60_000.0, positive=True)] | None


class Limits(_Frozen):
    """Pass/fail limits (core.metrics judges them); None switches a check off.

    Accuracy is judged against full scale, as bench makers quote it: |mean error| over the
    stable phase in % of the load motor's rated speed (``full_scale_speed``, rad/s at the
    sprocket) and torque (``full_scale_torque``, N·m at the sprocket; None: control.max_torque).
    The paper's Table 1 error, relative to the theoretical mean (errors under 2.5 %), is judged
    only where that mean is at least ``table1_min_share_pct`` % of full scale: near zero it
    divides by almost nothing. Response time: Figure 14C (max 68 ms → 100 ms allowed). Sync
    error 0.5 rad/s (Figure 10B peaks at 0.24 rad/s with cross-coupling, 1.20 rad/s without).
    Loop timing (overruns, lateness p99) is judged on real-time runs only (docs/realtime.md).
    """

    max_sync_error: SyncErrorLimit = 0.5  # rad/s, max |(ω_l − ω_l*) − (ω_r − ω_r*)|
    max_speed_error_fs_pct: PercentLimit = 0.2  # % of full_scale_speed, per side
    max_torque_error_fs_pct: PercentLimit = 0.5  # % of full_scale_torque, per side
    # rad/s at the sprocket (≈ 62 km/h on r = 0.286 m)
    full_scale_speed: Annotated[float, _up_to(1000.0, positive=True)] = 60.0
    # N·m at the sprocket; None → control.max_torque
    full_scale_torque: Annotated[float, _up_to(1e6, positive=True)] | None = None
    max_speed_error_pct: PercentLimit = 2.5  # Table 1, per side, over the stable phase
    max_torque_error_pct: PercentLimit = 2.5  # Table 1, per side, over the stable phase
    table1_min_share_pct: Annotated[float, Field(ge=0, le=100)] = 10.0  # % of full scale
    max_response_time_ms: TimeLimitMs = 100.0
    # the loop's timing, judged on real-time runs only (core.metrics): periods whose work did
    # not fit (None: off; 0 on a real-time computer) and the 99th percentile of how late each
    # period started (2 ms: two 1 kHz periods)
    max_overruns: Annotated[int, Field(ge=0, le=1_000_000_000)] | None = None
    max_lateness_p99_ms: TimeLimitMs = 2.0


class TimeWindow(_Frozen):
    start: Time
    end: Span

    @model_validator(mode="after")
    def _check_order(self) -> Self:
        if self.end <= self.start:
            _raise([_line_error(("end",), f"must be after start ({self.start} s)", self.end)])
        return self


# ---------------------------------------------------------------------------------------------
# segments


class Adhesion(_Frozen):
    """Ground adhesion coefficient φ per side: the largest tractive force a track can transmit
    divided by its normal load. Default 0.8: firm dry ground."""

    left: AdhesionValue = DEFAULT_ADHESION
    right: AdhesionValue = DEFAULT_ADHESION

    def as_pair(self) -> Pair:
        return Pair(self.left, self.right)


class Segment(_Frozen):
    """One time segment [start, end) of the test.

    Speed: give ``speed`` (m/s reached at ``end``, by a linear ramp from the previous segment's
    end speed, or ``initial_speed`` for the first) or ``acceleration`` (m/s², constant over the
    segment) — exactly one. Steering: ``steering_wheel_angle_deg`` (+ = left) or ``curvature``
    (1/m, + = left), at most one; neither means straight. Both are constant over the segment.

    Heading on the slope (θ = 0 faces uphill, counter-clockwise positive):
    ``heading_mode="fixed"`` holds ``heading_deg``; ``"follow-yaw"`` starts at ``heading_deg``
    and turns with the vehicle's yaw (a circular ramp). An omitted ``heading_deg`` carries on
    from the previous segment (0 for the first); a follow-yaw segment after a follow-yaw segment
    then continues the same turn.
    """

    start: Time
    end: Span
    speed: Speed | None = None
    acceleration: Annotated[float, _symmetric(MAX_ACCELERATION)] | None = None
    steering_wheel_angle_deg: Annotated[float, _symmetric(MAX_STEERING_WHEEL_DEG)] | None = None
    # below 2/B of the profile's vehicle too (TestProfile checks)
    curvature: Annotated[float, _symmetric(MAX_CURVATURE)] | None = None
    slope_deg: Annotated[float, Field(ge=0, le=MAX_SLOPE_DEG)] = 0.0
    heading_mode: HeadingMode = "fixed"
    heading_deg: Annotated[float, _symmetric(MAX_HEADING_DEG)] | None = None
    adhesion: Adhesion = Field(default_factory=Adhesion)

    @model_validator(mode="after")
    def _check_choices(self) -> Self:
        errors = []
        if self.end <= self.start:
            errors.append(_line_error(("end",), f"must be after start ({self.start} s)", self.end))
        if self.speed is None and self.acceleration is None:
            message = "give speed (m/s at the segment's end) or acceleration (m/s²)"
            errors.append(_line_error(("speed",), message, None))
        if self.speed is not None and self.acceleration is not None:
            message = "give either speed or acceleration, not both"
            errors.append(_line_error(("acceleration",), message, self.acceleration))
        if self.steering_wheel_angle_deg is not None and self.curvature is not None:
            message = "give either steering_wheel_angle_deg or curvature, not both"
            errors.append(_line_error(("curvature",), message, self.curvature))
        if errors:
            _raise(errors)
        return self

    @property
    def slope(self) -> float:
        return math.radians(self.slope_deg)

    @property
    def steering_wheel_angle(self) -> float | None:
        angle = self.steering_wheel_angle_deg
        return None if angle is None else math.radians(angle)

    @property
    def heading(self) -> float | None:
        """heading_deg in rad as given (None: carried on; ``state_at`` resolves it)."""
        return None if self.heading_deg is None else math.radians(self.heading_deg)

    def end_speed(self, start_speed: float) -> float:
        if self.speed is not None:
            return self.speed
        assert self.acceleration is not None  # guaranteed by _check_choices
        return start_speed + self.acceleration * (self.end - self.start)


# ---------------------------------------------------------------------------------------------
# disturbances (discriminated by ``type``)


class TorquePulse(_Frozen):
    """``amplitude`` N·m added to the side's shaft torque over [start, start + duration)."""

    type: Literal["torque-pulse"] = "torque-pulse"
    side: Side
    amplitude: Annotated[float, _symmetric(MAX_MOTOR_TORQUE)]  # and within control.max_torque
    start: Time
    duration: Span

    @property
    def end(self) -> float:
        return self.start + self.duration


class CommandDelay(_Frozen):
    """From ``start`` on, the side's command path is delayed by ``delay`` s (a later delay event
    on the same side replaces it; 0 removes it)."""

    type: Literal["delay"] = "delay"
    side: Side
    delay: Annotated[float, _up_to(MAX_DELAY_SAMPLES / LOWER_RATE_HZ[0])]  # and control.max_delay
    start: Time


class SensorBias(_Frozen):
    """From ``start`` on, the side's speed (rad/s) or torque (N·m) sensor reads ``value`` too
    high (a later bias on the same side and channel replaces it)."""

    type: Literal["sensor-bias"] = "sensor-bias"
    side: Side
    channel: Literal["speed", "torque"]
    # and within the fastest sprocket speed (speed) or control.max_torque (torque)
    value: Annotated[float, _symmetric(MAX_MOTOR_TORQUE)]
    start: Time


class AdhesionChange(_Frozen):
    """From ``start`` to the end of the test (or the next change on that side) the side's
    adhesion is ``value``, whatever the segments say."""

    type: Literal["adhesion-change"] = "adhesion-change"
    side: Side
    value: AdhesionValue
    start: Time


Disturbance = Annotated[
    TorquePulse | CommandDelay | SensorBias | AdhesionChange, Field(discriminator="type")
]
# ---------------------------------------------------------------------------------------------
# the environmental chamber (set-points go to the chamber's PLC, drivers/chamber)

# The set-points a profile may ask for: the default register map's ranges (core cannot read the
# map; drivers/chamber/session.py refuses a map whose ranges do not cover these).
CHAMBER_TEMPERATURE_C: Bounds = (-70.0, 180.0)
CHAMBER_HUMIDITY_PCT: Bounds = (0.0, 98.0)
ChamberTemperature = Annotated[float, _within(CHAMBER_TEMPERATURE_C)]  # °C
ChamberHumidity = Annotated[float, _within(CHAMBER_HUMIDITY_PCT)]  # % RH


class Conditioning(_Frozen):
    """Bring the chamber to ``temperature_c`` (and ``humidity_pct``; None: not regulated, the
    air is dried) before the drive test: the test starts once the chamber has stayed within the
    tolerances for ``hold_time`` s; not within ``timeout`` s of the start, the run fails."""

    temperature_c: ChamberTemperature
    humidity_pct: ChamberHumidity | None = None
    temperature_tolerance_c: Annotated[float, _up_to(20.0, positive=True)] = 1.0
    humidity_tolerance_pct: Annotated[float, _up_to(50.0, positive=True)] = 5.0
    hold_time: Annotated[float, _up_to(MAX_DURATION)] = 600.0  # s inside the tolerances
    timeout: Span = 7200.0  # s from the start of conditioning

    @model_validator(mode="after")
    def _check_timeout(self) -> Self:
        if self.timeout <= self.hold_time:
            message = f"must be longer than hold_time ({self.hold_time} s)"
            _raise([_line_error(("timeout",), message, self.timeout)])
        return self


class EnvironmentSegment(_Frozen):
    """The chamber's set-points from ``start`` (s of the test) until the next segment's."""

    start: Time
    temperature_c: ChamberTemperature
    humidity_pct: ChamberHumidity | None = None  # None: not regulated (dried)
    salt_spray: bool = False
    sand_dust: bool = False


class Environment(_Frozen):
    """The chamber's part of a test: conditioning before it, set-point segments during it
    (before the first segment the conditioning set-points hold)."""

    conditioning: Conditioning | None = None
    segments: tuple[EnvironmentSegment, ...] = ()

    @model_validator(mode="after")
    def _check_order(self) -> Self:
        errors = [
            _line_error(("segments", i, "start"),
                        f"must be after the previous segment's start ({before.start} s)",
                        after.start)
            for i, (before, after) in enumerate(itertools.pairwise(self.segments), 1)
            if after.start <= before.start
        ]
        if errors:
            _raise(errors)
        return self

    def setpoints_at(self, t: float) -> EnvironmentSegment | None:
        """The set-points in force at test time ``t`` (None: the chamber is not told)."""
        current = None
        if self.conditioning is not None:
            c = self.conditioning
            current = EnvironmentSegment(start=0.0, temperature_c=c.temperature_c,
                                         humidity_pct=c.humidity_pct)
        for segment in self.segments:
            if segment.start > t + TIME_TOLERANCE:
                break
            current = segment
        return current


DISTURBANCE_TYPES = ("torque-pulse", "delay", "sensor-bias", "adhesion-change")
_SEGMENT = TypeAdapter(Segment)
_DISTURBANCE: TypeAdapter[Any] = TypeAdapter(Disturbance)

# ---------------------------------------------------------------------------------------------
# the profile


class TestProfile(_Frozen):
    """A whole load-simulation test. Field order matters: cross-field checks of a field see
    the fields above it. Change a profile with ``replace`` (validated), not ``model_copy``."""

    __test__: ClassVar[bool] = False  # not a pytest test class

    name: Name
    description: Annotated[str, Field(max_length=MAX_DESCRIPTION_LENGTH)] = ""
    duration: Span  # s
    vehicle: VehicleSpec = Field(default_factory=_paper_vehicle)
    soil: SoilSpec = Field(default_factory=lambda: SoilSpec(**vars(PAPER_SOIL)))
    steering: SteeringConfig = Field(default_factory=SteeringConfig)
    control: ControlConfig = Field(default_factory=ControlConfig)
    initial_speed: Speed = 0.0  # m/s at t = 0
    segments: Annotated[tuple[Segment, ...], Field(min_length=1)]
    disturbances: tuple[Disturbance, ...] = ()
    environment: Environment | None = None  # the chamber; None: not used
    limits: Limits = Field(default_factory=Limits)
    stable_phase: TimeWindow | None = None  # None → the last segment
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)] = 0  # sensor noise (fits a 64-bit integer)

    # -- validation ---------------------------------------------------------------------------

    @field_validator("segments", mode="wrap")
    @classmethod
    def _check_segments(cls, value: Any, handler: Any, info: ValidationInfo) -> Any:
        errors: list[LineError] = []
        try:
            segments = handler(value)
            valid = list(enumerate(segments))
            count = len(segments)
        except ValidationError as exc:
            errors += _relayed(exc)
            valid = _valid_items(_SEGMENT, value)
            count = len(value) if isinstance(value, (list, tuple)) else 0
        errors += _timing_errors(valid, count, info.data.get("duration"))
        errors += _speed_errors(valid, info.data.get("initial_speed"))
        errors += _ground_and_steering_errors(
            valid, info.data.get("soil"), info.data.get("steering")
        )
        errors += _curvature_errors(valid, info.data.get("vehicle"))
        errors += _heading_errors(valid)
        if errors:
            _raise(errors)
        return segments

    @field_validator("disturbances", mode="wrap")
    @classmethod
    def _check_disturbances(cls, value: Any, handler: Any, info: ValidationInfo) -> Any:
        errors: list[LineError] = []
        try:
            disturbances = handler(value)
            valid = list(enumerate(disturbances))
        except ValidationError as exc:
            errors += _relayed(exc)
            valid = _valid_items(_DISTURBANCE, value)
        errors += _disturbance_errors(valid, info.data.get("duration"), info.data.get("control"))
        errors += _magnitude_errors(valid, info.data.get("vehicle"), info.data.get("control"))
        if errors:
            _raise(errors)
        return disturbances

    @field_validator("environment")
    @classmethod
    def _check_environment(cls, environment: Environment | None, info: ValidationInfo) -> Any:
        duration = info.data.get("duration")
        if environment is None or duration is None:
            return environment
        errors = [_line_error(("segments", i, "start"),
                              f"must be before the test's end ({duration} s)", segment.start)
                  for i, segment in enumerate(environment.segments)
                  if segment.start >= duration]
        if errors:
            _raise(errors)
        return environment

    @field_validator("stable_phase")
    @classmethod
    def _check_stable_phase(cls, window: TimeWindow | None, info: ValidationInfo) -> Any:
        duration = info.data.get("duration")
        if window is not None and duration is not None and window.end > duration + TIME_TOLERANCE:
            message = f"must not end after the test's duration ({duration} s)"
            _raise([_line_error(("end",), message, window.end)])
        return window

    def model_post_init(self, context: Any, /) -> None:
        _ = self._schedule  # compile now: the first run-time call stays as cheap as the rest

    @cached_property
    def _schedule(self) -> Schedule:
        return compile_schedule(self)

    # -- run time -----------------------------------------------------------------------------

    def state_at(self, t: float) -> ProfileState:
        """The profile's demands at time t (s, 0 <= t <= duration). Cheap (bisects over
        precomputed tables, no validation). At a segment boundary the later segment applies."""
        schedule = self._schedule
        if not -TIME_TOLERANCE <= t <= schedule.duration + TIME_TOLERANCE:
            raise ValueError(f"t: must be within [0, {schedule.duration}] s, got {t!r}")
        return schedule.state_at(t)

    def disturbances_at(self, t: float) -> DisturbanceState:
        """Disturbances active at time t: summed torque pulses, latest delay and biases."""
        return self._schedule.disturbances_at(t)

    @property
    def stable_window(self) -> tuple[float, float]:
        """(start, end) in s of the phase Table-1 style metrics use."""
        if self.stable_phase is not None:
            return self.stable_phase.start, self.stable_phase.end
        return self.segments[-1].start, self.segments[-1].end

    # -- serialisation ------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Every field, JSON types only; ``profile_from_dict(p.to_dict()) == p``."""
        return self.model_dump(mode="json")

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False, allow_unicode=True)


# ---------------------------------------------------------------------------------------------
# cross-field checks (each returns its errors; locations relative to the checked field)

Indexed = Sequence[tuple[int, Any]]


def _timing_errors(valid: Indexed, count: int, duration: float | None) -> list[LineError]:
    errors = []
    by_index = dict(valid)
    for index, segment in valid:
        if index == 0 and abs(segment.start) > TIME_TOLERANCE:
            message = "the first segment must start at 0 s (segments cover [0, duration])"
            errors.append(_line_error((0, "start"), message, segment.start))
        previous = by_index.get(index - 1)
        if previous is not None:
            gap = segment.start - previous.end
            if abs(gap) > TIME_TOLERANCE:
                kind = "overlap" if gap < 0 else "gap"
                message = (
                    f"must equal the previous segment's end ({previous.end} s) so segments are "
                    f"contiguous; got a {abs(gap):g} s {kind}"
                )
                errors.append(_line_error((index, "start"), message, segment.start))
        if duration is None:
            continue
        is_last = index == count - 1
        if is_last and abs(segment.end - duration) > TIME_TOLERANCE:
            message = f"the last segment must end at the test's duration ({duration} s)"
            errors.append(_line_error((index, "end"), message, segment.end))
        elif not is_last and segment.end > duration + TIME_TOLERANCE:
            message = f"must not end after the test's duration ({duration} s)"
            errors.append(_line_error((index, "end"), message, segment.end))
    return errors


def _speed_errors(valid: Indexed, initial_speed: float | None) -> list[LineError]:
    """An acceleration must not drive the target speed below 0 or above MAX_SPEED (checked
    while the chain of speeds from t = 0 is known, i.e. up to the first invalid segment)."""
    if initial_speed is None:
        return []
    errors = []
    speed = initial_speed
    for expected, (index, segment) in enumerate(valid):
        if index != expected:
            break
        speed = segment.end_speed(speed)
        if not 0 <= speed <= MAX_SPEED:
            message = (
                f"takes the target speed to {speed:g} m/s at {segment.end} s; must be within "
                f"[0, {MAX_SPEED:g}] m/s"
            )
            errors.append(_line_error((index, "acceleration"), message, segment.acceleration))
            speed = min(max(speed, 0.0), MAX_SPEED)
    return errors


def _curvature_errors(valid: Indexed, vehicle: VehicleSpec | None) -> list[LineError]:
    """|curvature| < 2/B: a turn radius inside the half-gauge has no steady state (Eq. 17)."""
    if vehicle is None:
        return []
    limit = 2.0 / vehicle.track_gauge
    message = (
        f"|curvature| must be < 2/track_gauge = {limit:.4g} 1/m (a turn radius outside the "
        f"vehicle's half-gauge, {vehicle.track_gauge / 2:g} m)"
    )
    return [
        _line_error((index, "curvature"), message, segment.curvature)
        for index, segment in valid
        if segment.curvature is not None and abs(segment.curvature) >= limit
    ]


def _ground_and_steering_errors(
    valid: Indexed, soil: SoilSpec | None, steering: SteeringConfig | None
) -> list[LineError]:
    errors = []
    for index, segment in valid:
        if soil is not None and segment.slope_deg > soil.max_slope_deg:
            message = (
                f"must be <= atan(E1) = {soil.max_slope_deg:.2f}° for this soil (E1 = {soil.E1}):"
                " steeper, its peak friction cannot hold the vehicle"
            )
            errors.append(_line_error((index, "slope_deg"), message, segment.slope_deg))
        angle = segment.steering_wheel_angle_deg
        if steering is not None and angle is not None and abs(angle) > steering.max_angle_deg:
            message = f"must be within ±{steering.max_angle_deg}° (the steering map's end stop)"
            errors.append(_line_error((index, "steering_wheel_angle_deg"), message, angle))
    return errors


def _heading_errors(valid: Indexed) -> list[LineError]:
    errors = []
    by_index = dict(valid)
    for index, segment in valid:
        previous = by_index.get(index - 1)
        follows_turn = previous is not None and previous.heading_mode == "follow-yaw"
        if segment.heading_mode == "fixed" and segment.heading_deg is None and follows_turn:
            message = (
                "required for a fixed heading after a follow-yaw segment (the heading reached "
                "there is only known at run time)"
            )
            errors.append(_line_error((index, "heading_deg"), message, None))
    return errors


def _disturbance_errors(
    valid: Indexed, duration: float | None, control: ControlConfig | None
) -> list[LineError]:
    errors = []
    for index, event in valid:
        if duration is not None and event.start >= duration:
            message = f"must be within the test's time span [0, {duration}) s"
            errors.append(_line_error((index, "start"), message, event.start))
        elif duration is not None and isinstance(event, TorquePulse):
            if event.end > duration + TIME_TOLERANCE:
                message = f"the pulse must end by the test's duration ({duration} s)"
                errors.append(_line_error((index, "duration"), message, event.duration))
        if control is not None and isinstance(event, CommandDelay):
            if event.delay > control.max_delay + TIME_TOLERANCE:
                message = (
                    f"must be <= {control.max_delay:g} s: the lower layer buffers "
                    f"{MAX_DELAY_SAMPLES} samples at {control.lower_rate_hz:g} Hz"
                )
                errors.append(_line_error((index, "delay"), message, event.delay))
    return errors


def _magnitude_errors(
    valid: Indexed, vehicle: VehicleSpec | None, control: ControlConfig | None
) -> list[LineError]:
    """Torques within the load motor's rating (control.max_torque); a speed-sensor bias within
    the fastest sprocket speed a profile can ask for (MAX_SPEED / sprocket_radius)."""
    errors = []
    for index, event in valid:
        if isinstance(event, TorquePulse) or getattr(event, "channel", None) == "torque":
            if control is None:
                continue
            field = "amplitude" if isinstance(event, TorquePulse) else "value"
            value = getattr(event, field)
            if abs(value) > control.max_torque:
                message = f"must be within ±control.max_torque = ±{control.max_torque:g} N·m"
                errors.append(_line_error((index, field), message, value))
        elif isinstance(event, SensorBias) and vehicle is not None:
            limit = MAX_SPEED / vehicle.sprocket_radius
            if abs(event.value) > limit:
                message = (
                    f"must be within ±{limit:.4g} rad/s (MAX_SPEED {MAX_SPEED:g} m/s at the "
                    f"sprocket radius {vehicle.sprocket_radius:g} m)"
                )
                errors.append(_line_error((index, "value"), message, event.value))
    return errors
