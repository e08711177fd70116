"""A validated test profile compiled for the loop: what it demands at each instant, cheaply.

``compile_schedule`` turns a ``TestProfile``'s segments and disturbances into lookup tables once
(when the profile is validated); at run time ``Schedule.state_at`` and ``disturbances_at``
bisect over them, with no pydantic and no validation on the loop's path. The profile's own
models live in ``core.profiles.schema``; this module reads them by their fields and their
disturbances by ``type``, so it does not import the schema.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

from core.pair import Pair

if TYPE_CHECKING:
    from core.profiles.schema import Segment, TestProfile

HeadingMode = Literal["fixed", "follow-yaw"]
_SIDE_INDEX = {"left": 0, "right": 1}


@dataclass(frozen=True, slots=True)
class ProfileState:
    """The profile's demands at one instant, SI.

    Follow-yaw heading: θ(t) = ``heading`` + ψ(t) − ψ(``heading_since``), ψ the vehicle's yaw
    as the loop integrates it; fixed heading: θ(t) = ``heading``. Exactly one of
    ``steering_wheel_angle`` (rad) and ``curvature`` (1/m) is not None.
    """

    segment_index: int
    speed: float  # target vehicle speed, m/s
    acceleration: float  # target vehicle acceleration, m/s²
    steering_wheel_angle: float | None
    curvature: float | None
    slope: float  # rad
    heading_mode: HeadingMode
    heading: float  # rad
    heading_since: float  # s
    adhesion: Pair


@dataclass(frozen=True, slots=True)
class DisturbanceState:
    """Disturbances active at one instant, per side, SI, for the bench emulator to inject."""

    torque: Pair  # N·m, sum of the active torque pulses
    delay: Pair  # s, command-path delay
    speed_bias: Pair  # rad/s
    torque_bias: Pair  # N·m


@dataclass(frozen=True, slots=True)
class _SegmentRow:
    start: float
    start_speed: float
    acceleration: float
    steering_wheel_angle: float | None
    curvature: float | None
    slope: float
    heading_mode: HeadingMode
    heading: float
    heading_since: float


@dataclass(frozen=True, slots=True)
class _Piecewise:
    """A piecewise-constant signal: values[k] on [times[k], times[k + 1]); times[0] = 0."""

    times: tuple[float, ...]
    values: tuple[Any, ...]

    def at(self, t: float) -> Any:
        return self.values[max(bisect_right(self.times, t) - 1, 0)]


def _piecewise(breakpoints: Iterable[float], value_at: Any) -> _Piecewise:
    times = tuple(sorted({0.0, *breakpoints}))
    return _Piecewise(times, tuple(value_at(t) for t in times))


@dataclass(frozen=True, slots=True)
class Schedule:
    """Everything ``state_at``/``disturbances_at`` need, precomputed once (no pydantic)."""

    duration: float
    segment_starts: tuple[float, ...]
    rows: tuple[_SegmentRow, ...]
    adhesion: _Piecewise
    disturbances: _Piecewise
    # the last (t, state) state_at gave: the loop and the emulated bench's driver ask for the
    # same t in turn, and a constant-speed segment's state is the same at every t (one slot,
    # replaced whole, so a reader never sees half of it)
    _last: list = field(default_factory=lambda: [None], compare=False, repr=False)

    def state_at(self, t: float) -> ProfileState:
        """The demands at time t (no range check; ``TestProfile.state_at`` has it). At a
        segment boundary the later segment applies."""
        last = self._last[0]
        if last is not None and last[0] == t:
            return last[1]
        index = max(bisect_right(self.segment_starts, t) - 1, 0)
        row = self.rows[index]
        speed = row.start_speed + row.acceleration * (t - row.start)
        adhesion = self.adhesion.at(t)
        state = None if last is None else last[1]
        # the same values as the last state (a zero speed could differ in its sign: built anew)
        if not (state is not None and state.segment_index == index and state.speed == speed
                and speed != 0.0 and state.adhesion is adhesion):  # fmt: skip
            state = ProfileState(
                segment_index=index,
                speed=speed,
                acceleration=row.acceleration,
                steering_wheel_angle=row.steering_wheel_angle,
                curvature=row.curvature,
                slope=row.slope,
                heading_mode=row.heading_mode,
                heading=row.heading,
                heading_since=row.heading_since,
                adhesion=adhesion,
            )
        self._last[0] = (t, state)
        return state

    def disturbances_at(self, t: float) -> DisturbanceState:
        return self.disturbances.at(t)


def compile_schedule(profile: TestProfile) -> Schedule:
    """The profile's segments and disturbances as lookup tables (once, at validation)."""
    rows = _segment_rows(profile.segments, profile.initial_speed)
    events = profile.disturbances
    pulse_ends = [d.end for d in events if d.type == "torque-pulse"]
    return Schedule(
        duration=profile.duration,
        segment_starts=tuple(row.start for row in rows),
        rows=rows,
        adhesion=_piecewise(
            [segment.start for segment in profile.segments]
            + [d.start for d in events if d.type == "adhesion-change"],
            lambda t: _adhesion_at(profile, t),
        ),
        disturbances=_piecewise(
            [d.start for d in events] + pulse_ends, lambda t: _disturbances_at(events, t)
        ),
    )


def _adhesion_at(profile: TestProfile, t: float) -> Pair:
    """Segment adhesion, overridden per side by the latest adhesion change started by t."""
    starts = [segment.start for segment in profile.segments]
    adhesion = profile.segments[max(bisect_right(starts, t) - 1, 0)].adhesion.as_pair()
    values = list(adhesion)
    changes = sorted(  # stable: list order breaks ties, the later event wins
        (d for d in profile.disturbances if d.type == "adhesion-change" and d.start <= t),
        key=lambda d: d.start,
    )
    for change in changes:
        values[_SIDE_INDEX[change.side]] = change.value
    return Pair(*values)


def _disturbances_at(events: Sequence[Any], t: float) -> DisturbanceState:
    torque = [0.0, 0.0]
    delay = [0.0, 0.0]
    bias = {"speed": [0.0, 0.0], "torque": [0.0, 0.0]}
    for event in sorted(events, key=lambda d: d.start):
        if event.start > t:
            break
        side = _SIDE_INDEX[event.side]
        if event.type == "torque-pulse" and t < event.end:
            torque[side] += event.amplitude
        elif event.type == "delay":
            delay[side] = event.delay
        elif event.type == "sensor-bias":
            bias[event.channel][side] = event.value
    return DisturbanceState(
        torque=Pair(*torque),
        delay=Pair(*delay),
        speed_bias=Pair(*bias["speed"]),
        torque_bias=Pair(*bias["torque"]),
    )


def _segment_rows(segments: Sequence[Segment], initial_speed: float) -> tuple[_SegmentRow, ...]:
    rows = []
    speed = initial_speed
    previous: _SegmentRow | None = None
    for segment in segments:
        end_speed = segment.end_speed(speed)
        heading, since = _resolve_heading(segment, previous)
        curvature = segment.curvature
        if curvature is None and segment.steering_wheel_angle_deg is None:
            curvature = 0.0  # neither given: straight
        row = _SegmentRow(
            start=segment.start,
            start_speed=speed,
            acceleration=(end_speed - speed) / (segment.end - segment.start),
            steering_wheel_angle=segment.steering_wheel_angle,
            curvature=curvature,
            slope=segment.slope,
            heading_mode=segment.heading_mode,
            heading=heading,
            heading_since=since,
        )
        rows.append(row)
        previous, speed = row, end_speed
    return tuple(rows)


def _resolve_heading(segment: Segment, previous: _SegmentRow | None) -> tuple[float, float]:
    """(heading in rad, time it was set) of a segment; see ``Segment`` for the rules."""
    if segment.heading_deg is not None:
        return math.radians(segment.heading_deg), segment.start
    if previous is None:
        return 0.0, segment.start
    continues_turn = segment.heading_mode == "follow-yaw" == previous.heading_mode
    if continues_turn:
        return previous.heading, previous.heading_since
    return previous.heading, segment.start
