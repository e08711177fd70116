"""Physical plausibility at the door: every number of a profile, its vehicle and soil has a range
(docs/test-runs.md, "Plausible ranges"); a value at its bound is accepted, one beyond is refused
naming the field's path; what validates runs headless to its end in virtual time."""

from __future__ import annotations

import copy
import math
from typing import Any

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from core.bench_interface import VirtualClock
from core.loop import run_loop
from core.params import PAPER_SOIL, PAPER_VEHICLE
from core.profiles import PRESETS, VehicleSpec, preset, profile_from_dict
from core.profiles.loading import ProfileError
from drivers.profile_bench import emulated_bench_for

pytestmark = pytest.mark.unit

PAPER_BOX = PAPER_VEHICLE.mass * (5.0**2 + 3.5**2) / 12  # yaw_inertia default, kg·m²
VEHICLE = VehicleSpec.from_params(PAPER_VEHICLE).model_dump() | {"yaw_inertia": None}
SOIL = {"k_c": PAPER_SOIL.k_c, "k_phi": PAPER_SOIL.k_phi, "n": PAPER_SOIL.n, "E1": PAPER_SOIL.E1,
        "E2": PAPER_SOIL.E2}  # fmt: skip
LIGHT = {"track_mass": 0.0}  # so that two tracks weigh less than a 100 kg vehicle
NARROW = {"track_width": 0.1}  # so that the tracks fit a 0.3 m gauge
SHORT_FIRST = {"start": 0.0, "end": 1.0}  # a 1 s first segment for the acceleration bounds


def base() -> dict[str, Any]:
    return {
        "name": "ranges",
        "duration": 20.0,
        "vehicle": dict(VEHICLE),
        "soil": dict(SOIL),
        "segments": [
            {"start": 0.0, "end": 10.0, "speed": 5.0},
            {"start": 10.0, "end": 20.0, "speed": 5.0},
        ],
    }


def with_value(path: str, value: Any, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """``base()`` with ``extra`` merged into the block ``path`` lies in, then ``path`` set."""
    data = base()
    *parents, leaf = path.split(".")
    block: Any = data
    for part in parents:
        block = block[int(part)] if part.isdigit() else block.setdefault(part, {})
    block.update(copy.deepcopy(extra or {}))
    if leaf == "acceleration":  # over the first second, from 0 up or from 25 m/s down
        block.pop("speed", None)
        data["segments"][1]["start"] = block["end"]
        data["initial_speed"] = 25.0 if value < 0 else 0.0
    if path == "duration":
        data["segments"][1]["end"] = value
    block[leaf] = value
    return data


def pulse(**fields: Any) -> dict[str, Any]:
    return {"disturbances": [{"type": "torque-pulse", "side": "left", "amplitude": 500.0,
                              "start": 1.0, "duration": 0.5, **fields}]}  # fmt: skip


def bias(channel: str) -> dict[str, Any]:
    return {"type": "sensor-bias", "side": "right", "channel": channel, "value": 0.0, "start": 1.0}


# (path, the bound itself: valid, just beyond it: refused, what else the block needs)
BOUNDS: list[tuple[str, Any, Any, dict[str, Any] | None]] = [
    ("name", "n" * 200, "n" * 201, None),
    ("description", "d" * 10_000, "d" * 10_001, None),
    ("duration", 86_400.0, 86_400.5, None),
    ("initial_speed", 25.0, 25.01, None),
    ("seed", 2**63 - 1, 2**63, None),
    ("segments.0.speed", 25.0, 25.01, None),
    ("segments.0.acceleration", 1.5 * 9.81, 1.5 * 9.81 + 0.01, SHORT_FIRST),
    ("segments.0.acceleration", -1.5 * 9.81, -1.5 * 9.81 - 0.01, SHORT_FIRST),
    ("segments.0.curvature", 0.5714, 2 / 3.5, None),  # |κ| < 2/B, B = 3.5 m
    ("segments.0.curvature", -0.5714, -2 / 3.5, None),
    ("segments.0.heading_deg", 360.0, 360.01, None),
    ("segments.0.heading_deg", -360.0, -360.01, None),
    ("segments.0.start", 0.0, -0.01, None),
    ("vehicle.mass", 100.0, 99.9, LIGHT),
    ("vehicle.mass", 200_000.0, 200_001.0, None),
    ("vehicle.track_gauge", 0.3, 0.29, NARROW),
    ("vehicle.track_gauge", 8.0, 8.01, None),
    ("vehicle.sprocket_radius", 0.05, 0.049, None),
    ("vehicle.sprocket_radius", 1.5, 1.51, None),
    ("vehicle.cg_height", 0.05, 0.049, None),
    ("vehicle.cg_height", 5.0, 5.01, None),
    ("vehicle.contact_length", 0.2, 0.19, None),
    ("vehicle.contact_length", 15.0, 15.01, None),
    ("vehicle.track_width", 0.02, 0.019, None),
    ("vehicle.track_width", 2.0, 2.01, None),
    ("vehicle.yaw_inertia", 0.1 * PAPER_BOX, 0.099 * PAPER_BOX, None),
    ("vehicle.yaw_inertia", 10 * PAPER_BOX, 10.01 * PAPER_BOX, None),
    ("vehicle.drag_coefficient", 3.0, 3.01, None),
    ("vehicle.frontal_area", 60.0, 60.1, None),
    ("vehicle.air_density", 0.5, 0.49, None),
    ("vehicle.air_density", 2.0, 2.01, None),
    ("vehicle.track_mass", 0.0, -0.01, None),
    ("vehicle.rotating_inertia", 1e5, 1.001e5, None),
    ("soil.k_c", 1e6, 1.001e6, None),
    ("soil.k_c", 1e-3, 0.0, None),
    ("soil.k_phi", 1e8, 1.001e8, None),
    ("soil.n", 0.05, 0.049, None),
    ("soil.n", 2.0, 2.01, None),
    ("soil.E1", 1.5, 1.51, None),
    ("soil.E2", 1000.0, 1000.1, None),
    ("soil.name", "s" * 200, "s" * 201, None),
    ("steering.max_yaw_rate", 5.0, 5.01, None),
    ("steering.max_angle_deg", 1080.0, 1080.1, None),
    ("control.upper_rate_hz", 10.0, 9.99, None),
    ("control.upper_rate_hz", 1000.0, 1000.1, None),
    ("control.lower_rate_hz", 100.0, 99.9, {"upper_rate_hz": 100.0}),
    ("control.lower_rate_hz", 10_000.0, 10_010.0, {"upper_rate_hz": 10.0}),
    ("control.max_torque", 100_000.0, 100_001.0, None),
    ("control.bench_inertia", 0.1, 0.099, None),
    ("control.bench_inertia", 10_000.0, 10_001.0, None),
    ("control.tracking_reach_time", 0.001, 0.00099, None),
    ("control.tracking_kp", 1e6, 1.001e6, None),
    ("control.tracking_ki", 1e7, 1.001e7, None),
    ("control.ccc_kp", 100.0, 100.1, None),
    ("control.ccc_ki", 1000.0, 1000.1, None),
    ("control.dob_cutoff_hz", 1000.0, 1000.1, {"lower_rate_hz": 10_000.0}),
    ("limits.max_sync_error", 100.0, 100.1, None),
    ("limits.max_speed_error_pct", 100.0, 100.1, None),
    ("limits.max_torque_error_pct", 100.0, 100.1, None),
    ("limits.max_response_time_ms", 60_000.0, 60_001.0, None),
    ("limits.max_lateness_p99_ms", 60_000.0, 60_001.0, None),
    ("limits.max_overruns", 1_000_000_000, 1_000_000_001, None),
    ("stable_phase.end", 20.0, 20.01, {"start": 10.0}),
]


@pytest.mark.parametrize(("path", "bound", "beyond", "extra"), BOUNDS,
                         ids=[f"{case[0]}={str(case[2])[:12]}" for case in BOUNDS])
def test_each_range_is_refused_just_beyond_its_bound_naming_the_path(
    path: str, bound: Any, beyond: Any, extra: dict[str, Any] | None
) -> None:
    profile = profile_from_dict(with_value(path, bound, extra))  # the bound itself is valid
    assert profile.to_dict() is not None
    with pytest.raises(ProfileError) as caught:
        profile_from_dict(with_value(path, beyond, extra))
    assert path in dict(caught.value.errors), caught.value.errors


# the cross-field bounds: a disturbance's torque within the profile's own load motor
DISTURBANCE_BOUNDS = [
    ("amplitude", pulse(amplitude=30_000.0), pulse(amplitude=-30_000.5)),  # max_torque 30 kN·m
    ("amplitude", pulse(amplitude=500.0) | {"control": {"max_torque": 500.0}},
     pulse(amplitude=500.5) | {"control": {"max_torque": 500.0}}),
    ("value", {"disturbances": [bias("torque") | {"value": 30_000.0}]},
     {"disturbances": [bias("torque") | {"value": 30_001.0}]}),
    ("value", {"disturbances": [bias("speed") | {"value": 25.0 / 0.286}]},  # MAX_SPEED / r
     {"disturbances": [bias("speed") | {"value": 87.5}]}),
    ("duration", pulse(duration=19.0), pulse(duration=19.01)),  # ends by the test's end
]


@pytest.mark.parametrize(("field", "valid", "refused"), DISTURBANCE_BOUNDS)
def test_disturbance_magnitudes_stay_within_the_profiles_motor_and_speed(
    field: str, valid: dict[str, Any], refused: dict[str, Any]
) -> None:
    profile_from_dict(base() | valid)
    with pytest.raises(ProfileError) as caught:
        profile_from_dict(base() | refused)
    assert f"disturbances.0.{field}" in dict(caught.value.errors)


def test_the_curvature_bound_is_the_profiles_own_vehicles_2_over_b() -> None:
    """κ = 0.6 1/m: outside the paper vehicle's 2/3.5 = 0.571, inside a 3.2 m gauge's 0.625."""
    data = with_value("segments.0.curvature", 0.6)
    with pytest.raises(ProfileError, match=r"segments\.0\.curvature: \|curvature\| must be < "):
        profile_from_dict(data)
    data["vehicle"] |= {"track_gauge": 3.2}
    assert profile_from_dict(data).segments[0].curvature == 0.6


def test_an_acceleration_must_not_ramp_beyond_the_speed_envelope() -> None:
    data = base()
    data["segments"][1] = {"start": 10.0, "end": 20.0, "acceleration": 2.5}  # 5 → 30 m/s
    with pytest.raises(ProfileError, match=r"segments\.1\.acceleration: .*30 m/s .*\[0, 25\]"):
        profile_from_dict(data)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_is_inside_the_ranges(name: str) -> None:
    assert profile_from_dict(preset(name).to_dict()) == preset(name)


# --- generated profiles: refused naming a field, or run to the end --------------------------

# (plausible, absurd) values of the numbers a generated profile varies
GENERATED = {
    "duration": (st.floats(0.05, 0.25), st.sampled_from([0.0, -1.0, 1e9, math.inf])),
    "initial_speed": (st.floats(0.0, 8.0), st.sampled_from([-1.0, 1e9])),
    "speed": (st.floats(0.0, 10.0), st.sampled_from([-3.0, 30.0, 1e9])),
    "curvature": (st.floats(-0.5, 0.5), st.sampled_from([0.58, -1e6, 1e6])),
    "slope_deg": (st.floats(0.0, 20.0), st.sampled_from([-5.0, 60.0])),
    "mass": (st.floats(5_000.0, 60_000.0), st.sampled_from([1.0, 1e30])),
    "upper_rate_hz": (st.sampled_from([50.0, 100.0, 200.0]), st.sampled_from([1e9, 5.0, 30.0])),
    "lower_rate_hz": (st.sampled_from([1000.0, 2000.0]), st.sampled_from([1e9, 50.0, 1500.0])),
    "amplitude": (st.floats(-3000.0, 3000.0), st.sampled_from([1e12, -1e12, 40_000.0])),
    "description": (st.just("a test"), st.just("x" * 20_000)),
}


@st.composite
def profile_dicts(draw: st.DrawFn) -> dict[str, Any]:
    """A profile with a few (often none) of its numbers absurd."""
    absurd = draw(st.sets(st.sampled_from(sorted(GENERATED)), max_size=3))
    value = {name: draw(pair[name in absurd]) for name, pair in GENERATED.items()}
    duration = value["duration"]
    return {
        "name": "generated",
        "description": value["description"],
        "duration": duration,
        "vehicle": VEHICLE | {"mass": value["mass"]},
        "control": {"upper_rate_hz": value["upper_rate_hz"],
                    "lower_rate_hz": value["lower_rate_hz"]},
        "initial_speed": value["initial_speed"],
        "segments": [{"start": 0.0, "end": duration, "speed": value["speed"],
                      "curvature": value["curvature"], "slope_deg": value["slope_deg"]}],
        "disturbances": [{"type": "torque-pulse", "side": "left", "amplitude": value["amplitude"],
                          "start": 0.0, "duration": duration / 2}],
    }  # fmt: skip


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(profile_dicts())
def test_a_generated_profile_is_refused_naming_a_field_or_runs_to_its_end(
    data: dict[str, Any],
) -> None:
    try:
        profile = profile_from_dict(data)
    except ProfileError as refused:
        paths = [path for path, _ in refused.errors]
        assert paths and all(path and path != "(document)" for path in paths), refused.errors
        event("refused")
        return
    clock = VirtualClock()
    result = run_loop(profile, emulated_bench_for(profile, clock), clock, keep_trace=False)
    event(f"ran: {result.status}")
    kinds = [loop_event.kind for loop_event in result.events]
    assert kinds[0] == "start" and kinds[-1] == "end"
    period = profile.control.lower_period
    if result.status == "completed":  # every period ran
        assert result.end_time == pytest.approx(profile.duration - period, abs=1.5 * period)
    else:  # or a safety limit stopped it, with its event: never an exception, never a hang
        assert result.status == "failed" and {"limit_trip", "fault"} & set(kinds)
