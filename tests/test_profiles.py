"""Test profiles: presets, serialisation round trips, state_at numbers, and bad input."""

from __future__ import annotations

import copy
import json
import math
from typing import Any

import pytest
import yaml

from core.pair import Pair
from core.params import PAPER_VEHICLE, VehicleParams
from core.profiles import (
    MAX_DELAY_SAMPLES,
    PRESETS,
    VEHICLE_30T,
    ProfileError,
    load_profile,
    preset,
    preset_names,
    profile_from_dict,
)
from core.profiles import TestProfile as Profile  # renamed: pytest would try to collect it

pytestmark = pytest.mark.unit


def base(**changes: Any) -> dict[str, Any]:
    """A small valid profile as plain data (paper vehicle and soil by default)."""
    data: dict[str, Any] = {
        "name": "base",
        "duration": 20.0,
        "segments": [
            {"start": 0.0, "end": 10.0, "speed": 5.0},
            {"start": 10.0, "end": 20.0, "speed": 5.0},
        ],
    }
    data.update(changes)
    return data


def errors_of(data: dict[str, Any]) -> dict[str, str]:
    with pytest.raises(ProfileError) as caught:
        profile_from_dict(data)
    return dict(caught.value.errors)


# --- presets and round trips -----------------------------------------------------------------


def test_all_preset_names_are_available() -> None:
    assert set(preset_names()) == {
        "straight",
        "pulse-disturbance",
        "delay-disturbance",
        "ramp-steering",
        "load-steering-test",
        "cold-start",
        "load-steering-hot",
    }
    with pytest.raises(ValueError, match="preset: must be one of"):
        preset("no-such-test")


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_preset_round_trips_through_json_and_yaml(name: str, tmp_path: Any) -> None:
    profile = preset(name)
    assert load_profile(profile.to_json()) == profile
    assert load_profile(profile.to_yaml()) == profile
    assert profile_from_dict(json.loads(json.dumps(profile.to_dict()))).to_dict() == (
        profile.to_dict()
    )
    for suffix, text in ((".json", profile.to_json()), (".yml", profile.to_yaml())):
        path = tmp_path / f"{name}{suffix}"
        path.write_text(text, encoding="utf-8")
        assert load_profile(path) == profile
        assert load_profile(str(path)) == profile


def test_yaml_written_by_hand_with_defaults_and_exponents() -> None:
    text = """
name: hand-written
duration: 12
soil: {k_c: 13.19e3, k_phi: 692.5e3, n: 0.5, E1: 0.44, E2: 20}
segments:
  - {start: 0, end: 12, speed: 3, steering_wheel_angle_deg: 30}
"""
    profile = load_profile(text)
    assert profile.soil.k_c == 13190.0  # PyYAML reads 13.19e3 as a string; pydantic parses it
    assert profile.vehicle.to_params() == PAPER_VEHICLE
    state = profile.state_at(6.0)
    assert state.speed == pytest.approx(1.5)
    assert state.steering_wheel_angle == pytest.approx(math.radians(30.0))
    assert state.curvature is None


def test_pulse_preset_puts_500_nm_on_the_left_at_14_s() -> None:
    profile = preset("pulse-disturbance")
    during = profile.disturbances_at(14.0)
    assert during.torque == Pair(500.0, 0.0)
    assert profile.disturbances_at(13.0).torque == Pair(0.0, 0.0)
    assert profile.state_at(14.0).speed == pytest.approx(5.0)
    assert profile.state_at(14.0).curvature == 0.0


def test_delay_preset_delays_the_left_from_10_s_while_torque_changes() -> None:
    profile = preset("delay-disturbance")
    assert profile.disturbances_at(9.99).delay == Pair(0.0, 0.0)
    assert profile.disturbances_at(10.0).delay == Pair(0.1, 0.0)
    assert profile.state_at(9.9).acceleration == 0.0
    assert profile.state_at(10.0).acceleration == pytest.approx(1.0)  # driving torque changes
    assert profile.state_at(13.0).speed == pytest.approx(5.0)


def test_ramp_steering_preset_is_a_left_turn_on_a_10_degree_circular_ramp() -> None:
    profile = preset("ramp-steering")
    assert profile.duration == 60.0
    state = profile.state_at(30.2)
    assert state.curvature == pytest.approx(1 / 50)  # 50 m radius, + = left
    assert state.speed == pytest.approx(5.0)
    assert state.slope == pytest.approx(math.radians(10.0))
    assert (state.heading_mode, state.heading, state.heading_since) == ("follow-yaw", 0.0, 0.0)
    assert profile.disturbances_at(30.2).torque == Pair(2000.0, 0.0)  # inner side = left


def test_load_steering_preset_is_the_30_t_vehicle_at_18_5_kmh_on_50_m() -> None:
    profile = preset("load-steering-test")
    assert profile.vehicle == VEHICLE_30T
    params = profile.vehicle.to_params()
    assert isinstance(params, VehicleParams) and params.mass == 30_000.0
    start, end = profile.stable_window
    for t in (start, end):
        state = profile.state_at(t)
        assert state.speed * 3.6 == pytest.approx(18.5)
        assert state.acceleration == 0.0
        assert state.curvature == pytest.approx(0.02)
        assert state.slope == 0.0
    assert profile.state_at(5.0).acceleration > 0  # start-up phase before the stable one


# --- state_at --------------------------------------------------------------------------------


def test_state_at_ramps_linearly_and_takes_the_later_segment_at_a_boundary() -> None:
    profile = profile_from_dict(
        base(
            initial_speed=1.0,
            segments=[
                {"start": 0.0, "end": 4.0, "speed": 5.0},  # 1 → 5 m/s: 1 m/s²
                {"start": 4.0, "end": 10.0, "acceleration": -0.5},  # 5 → 2 m/s
                {"start": 10.0, "end": 20.0, "speed": 2.0},
            ],
        )
    )
    assert profile.state_at(0.0).speed == pytest.approx(1.0)
    assert profile.state_at(3.0).speed == pytest.approx(4.0)
    assert profile.state_at(3.0).acceleration == pytest.approx(1.0)
    at_boundary = profile.state_at(4.0)
    assert (at_boundary.segment_index, at_boundary.acceleration) == (1, -0.5)
    assert profile.state_at(8.0).speed == pytest.approx(3.0)
    assert profile.state_at(20.0).speed == pytest.approx(2.0)
    assert profile.state_at(15.0).acceleration == pytest.approx(0.0)
    with pytest.raises(ValueError, match=r"t: must be within \[0, 20.0\]"):
        profile.state_at(20.5)


def test_state_at_follow_yaw_continues_and_resets_heading() -> None:
    profile = profile_from_dict(
        base(
            duration=40.0,
            segments=[
                {"start": 0, "end": 10, "speed": 5, "heading_deg": 90, "slope_deg": 5},
                {"start": 10, "end": 20, "speed": 5, "heading_mode": "follow-yaw",
                 "curvature": 0.02, "slope_deg": 5},
                {"start": 20, "end": 30, "speed": 5, "heading_mode": "follow-yaw",
                 "curvature": 0.02},
                {"start": 30, "end": 40, "speed": 5, "heading_mode": "follow-yaw",
                 "heading_deg": -45},
            ],
        )
    )
    fixed = profile.state_at(5.0)
    assert (fixed.heading_mode, fixed.heading) == ("fixed", pytest.approx(math.pi / 2))
    first_turn = profile.state_at(12.0)  # starts from the fixed heading before it
    assert first_turn.heading_mode == "follow-yaw"
    assert (first_turn.heading, first_turn.heading_since) == (pytest.approx(math.pi / 2), 10.0)
    continued = profile.state_at(25.0)  # same turn: same anchor
    assert (continued.heading, continued.heading_since) == (pytest.approx(math.pi / 2), 10.0)
    assert continued.slope == 0.0
    reset = profile.state_at(35.0)
    assert (reset.heading, reset.heading_since) == (pytest.approx(-math.pi / 4), 30.0)
    assert reset.curvature == 0.0  # neither steering field: straight


def test_state_at_applies_adhesion_changes_over_segment_values() -> None:
    segments = [
        {"start": 0, "end": 10, "speed": 5, "adhesion": {"left": 0.6}},
        {"start": 10, "end": 20, "speed": 5, "adhesion": {"left": 0.7, "right": 0.5}},
    ]
    disturbances = [
        {"type": "adhesion-change", "side": "right", "value": 0.2, "start": 15.0},
        {"type": "adhesion-change", "side": "left", "value": 0.3, "start": 4.0},
        {"type": "adhesion-change", "side": "left", "value": 0.1, "start": 12.0},
    ]
    profile = profile_from_dict(base(segments=segments, disturbances=disturbances))
    assert profile.state_at(3.9).adhesion == Pair(0.6, 0.8)  # right: default firm ground
    assert profile.state_at(4.0).adhesion == Pair(0.3, 0.8)
    assert profile.state_at(11.0).adhesion == Pair(0.3, 0.5)  # event outlasts the segment
    assert profile.state_at(12.0).adhesion == Pair(0.1, 0.5)
    assert profile.state_at(16.0).adhesion == Pair(0.1, 0.2)


def test_disturbances_at_sums_pulses_and_keeps_the_latest_delay_and_bias() -> None:
    disturbances = [
        {"type": "torque-pulse", "side": "left", "amplitude": 500, "start": 2, "duration": 2},
        {"type": "torque-pulse", "side": "left", "amplitude": -200, "start": 3, "duration": 4},
        {"type": "delay", "side": "right", "delay": 0.1, "start": 1},
        {"type": "delay", "side": "right", "delay": 0.0, "start": 8},
        {"type": "sensor-bias", "side": "left", "channel": "torque", "value": 50, "start": 5},
        {"type": "sensor-bias", "side": "right", "channel": "speed", "value": 0.2, "start": 6},
    ]
    profile = profile_from_dict(base(disturbances=disturbances))
    assert profile.disturbances_at(3.5).torque == Pair(300.0, 0.0)
    assert profile.disturbances_at(4.0).torque == Pair(-200.0, 0.0)  # first pulse ended
    assert profile.disturbances_at(7.0).torque == Pair(0.0, 0.0)
    assert profile.disturbances_at(5.0).delay == Pair(0.0, 0.1)
    assert profile.disturbances_at(9.0).delay == Pair(0.0, 0.0)  # removed by a 0 s delay
    late = profile.disturbances_at(9.0)
    assert (late.torque_bias, late.speed_bias) == (Pair(50.0, 0.0), Pair(0.0, 0.2))


def test_control_and_vehicle_accessors_are_si() -> None:
    profile = profile_from_dict(base(control={"upper_rate_hz": 50, "lower_rate_hz": 2000}))
    assert profile.control.lower_steps_per_upper == 40
    assert profile.control.max_delay == pytest.approx(MAX_DELAY_SAMPLES / 2000)
    assert profile.steering.max_angle == pytest.approx(math.radians(120.0))
    assert profile.stable_window == (10.0, 20.0)  # default: the last segment
    assert profile.vehicle.to_params().yaw_inertia == pytest.approx(PAPER_VEHICLE.yaw_inertia)
    changed = profile.replace(control=profile.control.replace(cross_coupling=False))
    assert changed.control.cross_coupling is False and profile.control.cross_coupling is True


# --- bad input -------------------------------------------------------------------------------


def test_unknown_fields_are_rejected_at_their_path() -> None:
    data = base(colour="red")
    data["segments"][1]["sped"] = 5.0
    data["control"] = {"crosscoupling": False}
    errors = errors_of(data)
    assert set(errors) == {"colour", "segments.1.sped", "control.crosscoupling"}
    assert all("Extra inputs" in message for message in errors.values())


def test_negative_duration_is_rejected() -> None:
    errors = errors_of(base(duration=-1.0))
    assert list(errors) == ["duration"]
    assert "greater than 0" in errors["duration"]


@pytest.mark.parametrize(
    ("second_start", "word"), [(9.0, "1 s overlap"), (10.5, "0.5 s gap")]
)
def test_overlapping_or_gapped_segments_are_rejected(second_start: float, word: str) -> None:
    data = base()
    data["segments"][1]["start"] = second_start
    errors = errors_of(data)
    assert list(errors) == ["segments.1.start"]
    assert word in errors["segments.1.start"]


def test_segments_must_cover_zero_to_duration() -> None:
    data = base()
    data["segments"][0]["start"] = 1.0
    data["segments"][1]["end"] = 18.0
    errors = errors_of(data)
    assert set(errors) == {"segments.0.start", "segments.1.end"}
    assert "20.0 s" in errors["segments.1.end"]


def test_disturbance_outside_the_time_span_is_rejected() -> None:
    disturbances = [
        {"type": "torque-pulse", "side": "left", "amplitude": 500, "start": 19.8, "duration": 0.5},
        {"type": "sensor-bias", "side": "right", "channel": "speed", "value": 0.1, "start": 20.0},
        {"type": "adhesion-change", "side": "left", "value": 0.3, "start": -1.0},
        {"type": "delay", "side": "left", "delay": 0.1, "start": 10.0},  # fine
    ]
    errors = errors_of(base(disturbances=disturbances))
    assert set(errors) == {
        "disturbances.0.duration",
        "disturbances.1.start",
        "disturbances.2.start",
    }


def test_delay_longer_than_the_buffer_is_rejected_at_the_loop_rate() -> None:
    delay = [{"type": "delay", "side": "left", "delay": 0.5, "start": 10.0}]
    profile_from_dict(base(disturbances=delay))  # 0.5 s fits 1000 samples at 1 kHz
    slow = {"lower_rate_hz": 5000.0, "upper_rate_hz": 100.0}  # buffer holds 0.2 s
    errors = errors_of(base(disturbances=delay, control=slow))
    assert list(errors) == ["disturbances.0.delay"]
    assert "0.2 s" in errors["disturbances.0.delay"]


def test_upper_rate_must_divide_the_lower_rate() -> None:
    errors = errors_of(base(control={"upper_rate_hz": 300.0}))
    assert list(errors) == ["control.upper_rate_hz"]
    profile_from_dict(base(control={"upper_rate_hz": 250.0}))  # 1000 / 250 = 4 steps


def test_slope_beyond_45_degrees_or_the_soil_friction_is_rejected() -> None:
    data = base()
    data["segments"][0]["slope_deg"] = 50.0
    data["segments"][1]["slope_deg"] = 30.0  # > atan(0.44) = 23.75° on the paper's soil
    errors = errors_of(data)
    assert set(errors) == {"segments.0.slope_deg", "segments.1.slope_deg"}
    assert "23.75" in errors["segments.1.slope_deg"]
    grippy = {"k_c": 13.19e3, "k_phi": 692.5e3, "n": 0.5, "E1": 0.8, "E2": 20.0}
    data["segments"][0]["slope_deg"] = 0.0
    assert profile_from_dict({**data, "soil": grippy}).segments[1].slope_deg == 30.0


def test_negative_adhesion_is_rejected() -> None:
    data = base(disturbances=[{"type": "adhesion-change", "side": "right", "value": -0.1,
                               "start": 5.0}])
    data["segments"][1]["adhesion"] = {"left": -0.2}
    errors = errors_of(data)
    assert set(errors) == {"segments.1.adhesion.left", "disturbances.0.value"}


def test_steering_angle_beyond_the_map_and_ambiguous_choices_are_rejected() -> None:
    data = base(steering={"max_angle_deg": 90.0})
    data["segments"][0].update(steering_wheel_angle_deg=-95.0)
    data["segments"][1].update(steering_wheel_angle_deg=10.0, curvature=0.02,
                               acceleration=0.1)
    errors = errors_of(data)
    assert set(errors) == {
        "segments.0.steering_wheel_angle_deg",
        "segments.1.curvature",
        "segments.1.acceleration",
    }
    assert "±90.0°" in errors["segments.0.steering_wheel_angle_deg"]


def test_speed_target_must_be_given_and_stay_non_negative() -> None:
    data = base()
    data["segments"][0] = {"start": 0.0, "end": 10.0, "acceleration": 0.2}  # 0 → 2 m/s
    data["segments"][1] = {"start": 10.0, "end": 20.0, "acceleration": -0.3}  # → -1 m/s
    errors = errors_of(data)
    assert list(errors) == ["segments.1.acceleration"]
    assert "-1 m/s" in errors["segments.1.acceleration"]
    del data["segments"][1]["acceleration"]
    assert list(errors_of(data)) == ["segments.1.speed"]


def test_vehicle_params_errors_surface_at_the_field_path() -> None:
    vehicle = VEHICLE_30T.model_dump() | {"track_gauge": 1.5, "track_width": 1.8}
    errors = errors_of(base(vehicle=vehicle))
    assert list(errors) == ["vehicle.track_width"]
    assert "track_gauge (1.5 m)" in errors["vehicle.track_width"]


def test_three_independent_mistakes_report_three_errors() -> None:
    data = base(duration=-5.0)
    data["segments"][1]["start"] = 9.0
    data["disturbances"] = [{"type": "delay", "side": "left", "delay": 1.5, "start": 10.0}]
    with pytest.raises(ProfileError) as caught:
        profile_from_dict(data)
    paths = [path for path, _ in caught.value.errors]
    assert sorted(paths) == ["disturbances.0.delay", "duration", "segments.1.start"]
    lines = str(caught.value).splitlines()
    assert len(lines) == 3
    assert any(line.startswith("segments.1.start: must equal") for line in lines)
    assert isinstance(caught.value, ValueError)


def test_errors_inside_invalid_lists_do_not_hide_the_other_items_checks() -> None:
    data = base(duration=30.0)
    data["segments"] = [
        {"start": 0, "end": 10, "speed": 5, "slope_deg": -1},  # invalid on its own
        {"start": 10, "end": 20, "speed": 5},
        {"start": 21, "end": 30, "speed": 5},  # gap after a valid segment
    ]
    data["disturbances"] = [
        {"type": "torque-pulse", "side": "middle", "amplitude": 1, "start": 1, "duration": 1},
        {"type": "delay", "side": "left", "delay": 0.1, "start": 31},
    ]
    errors = errors_of(data)
    assert set(errors) == {
        "segments.0.slope_deg",
        "segments.2.start",
        "disturbances.0.side",
        "disturbances.1.start",
    }


def test_documents_that_are_not_profiles_are_rejected() -> None:
    with pytest.raises(ProfileError, match=r"^\(document\): invalid JSON"):
        load_profile('{"name": "x",')
    with pytest.raises(ProfileError, match=r"^\(document\): must be a mapping"):
        load_profile("- just\n- a list\n")
    with pytest.raises(ProfileError, match="file suffix"):
        load_profile(PathLikeStub("profile.toml"))


class PathLikeStub:
    def __init__(self, path: str) -> None:
        self.path = path

    def __fspath__(self) -> str:
        return self.path


def test_profiles_are_frozen_and_validated_on_replace() -> None:
    profile = preset("straight")
    with pytest.raises(ValueError):
        profile.duration = 5.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        profile.replace(duration=-1.0)
    data = copy.deepcopy(profile.to_dict())
    assert yaml.safe_load(profile.to_yaml()) == data
    assert isinstance(Profile.model_validate(data), Profile)


def test_stable_phase_must_lie_inside_the_test() -> None:
    errors = errors_of(base(stable_phase={"start": 15.0, "end": 25.0}))
    assert list(errors) == ["stable_phase.end"]
    assert list(errors_of(base(stable_phase={"start": 15.0, "end": 12.0}))) == ["stable_phase.end"]
    profile = profile_from_dict(base(stable_phase={"start": 12.0, "end": 18.0}))
    assert profile.stable_window == (12.0, 18.0)
