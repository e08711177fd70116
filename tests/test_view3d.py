"""The 3D view: its scene is built from a run's state (no browser, no GPU: viser keeps the
scene on the server, so its nodes can be read back)."""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator

import numpy as np
import pytest

from app.live import LiveHub
from app.view3d import (
    CELLS,
    RunInfo,
    SceneState,
    VehicleScene,
    View3D,
    pressure_colours,
    reference_pressure,
    scene_state,
    vehicle_orientation,
)
from core.profiles import preset
from tests.helpers import eventually

pytestmark = pytest.mark.integration

PROFILE = preset("load-steering-test")
VEHICLE, SOIL = PROFILE.vehicle.to_params(), PROFILE.soil.to_params()


def sample(slope_deg: float = 0.0, heading_deg: float = 0.0, speed: float = 5.0,
           curvature: float = 0.0) -> dict[str, float]:
    return {"slope": math.radians(slope_deg), "heading": math.radians(heading_deg),
            "vehicle_speed": speed, "curvature": curvature}


@pytest.fixture(scope="module")
def viser_server() -> Iterator[object]:
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()


def test_the_pressure_under_each_track_carries_its_normal_load() -> None:
    state, turn = scene_state(VEHICLE, SOIL, sample(10, 90, curvature=0.02))
    assert turn is not None and turn.converged
    cell = VEHICLE.contact_length / CELLS
    for load, pressure in zip(state.normal_load, state.pressure, strict=True):
        assert np.sum(pressure) * cell * VEHICLE.track_width == pytest.approx(load, rel=1e-6)
    # heading +90° on a slope puts the right side uphill: the left track carries more
    assert state.normal_load.left > state.normal_load.right


def test_climbing_shifts_the_pressure_to_the_rear() -> None:
    state, _ = scene_state(VEHICLE, SOIL, sample(15, 0))
    assert state.pressure_centre_offset > 0  # behind mid-track
    rear, front = state.pressure.left[0], state.pressure.left[-1]
    assert rear > front  # Figure 4B's trapezoid: small front, large rear
    assert state.turn_centre is None and state.instant_centres is None  # straight


def test_a_left_turn_has_its_centres_to_the_left() -> None:
    state, turn = scene_state(VEHICLE, SOIL, sample(curvature=1 / 30))
    x, y = state.turn_centre
    assert x == pytest.approx(-30.0) and y == pytest.approx(turn.turn_centre_offset)
    (x_left, _), (x_right, _) = state.instant_centres
    half = VEHICLE.track_gauge / 2
    assert x_left == pytest.approx(-half - turn.instant_centre_offset.left)
    assert x_right == pytest.approx(half + turn.instant_centre_offset.right)
    assert state.thrust.right > 0 > state.thrust.left  # the outer track drives, the inner brakes


def test_standing_still_and_bad_samples() -> None:
    state, turn = scene_state(VEHICLE, SOIL, sample(10, 90, speed=0.0))
    assert turn is None and state.note == "standing"
    assert state.normal_load.left > state.normal_load.right  # Eq. 19 still holds
    with pytest.raises(ValueError, match="sample.heading"):
        scene_state(VEHICLE, SOIL, {**sample(), "heading": math.nan})


def test_pressure_colours_follow_one_scale() -> None:
    reference = reference_pressure(VEHICLE)
    colours = pressure_colours(np.array([0.0, reference, 2 * reference, 5 * reference]), reference)
    assert colours.shape == (4, 3) and colours.dtype == np.uint8
    assert (colours[2] == colours[3]).all()  # clipped at the top of the scale
    assert len({tuple(c) for c in colours[:3]}) == 3
    with pytest.raises(ValueError, match="reference"):
        pressure_colours(np.zeros(2), 0.0)


def forward(wxyz: np.ndarray) -> np.ndarray:
    """Where the body's +y (forward) points in the world: the rotation's second column."""
    w, x, y, z = wxyz
    return np.array([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)])


def test_the_body_faces_uphill_at_heading_zero_and_turns_counter_clockwise() -> None:
    slope = math.radians(20)
    np.testing.assert_allclose(forward(vehicle_orientation(slope, 0.0)),
                               [0.0, math.cos(slope), math.sin(slope)], atol=1e-12)
    np.testing.assert_allclose(forward(vehicle_orientation(0.0, math.pi / 2)), [-1.0, 0.0, 0.0],
                               atol=1e-12)


def mean_redness(scene: VehicleScene, side: str) -> float:
    colours = scene.nodes[f"/vehicle/pressure_{side}"].batched_colors
    return float(np.mean(colours[:, 0].astype(float) - colours[:, 2].astype(float)))


def test_the_scene_shows_the_state(viser_server: object) -> None:
    scene = VehicleScene(viser_server.scene, VEHICLE)
    for name in ("/slope", "/slope/grid", "/vehicle", "/vehicle/hull", "/vehicle/track_left",
                 "/vehicle/track_right", "/vehicle/heading", "/vehicle/pressure_left",
                 "/vehicle/pressure_right", "/vehicle/turn_centre", "/vehicle/forces",
                 "/vehicle/instant_centre_left", "/vehicle/instant_centre_right"):
        assert name in scene.nodes

    downhill_left, _ = scene_state(VEHICLE, SOIL, sample(12, 90, curvature=0.02))
    scene.show(downhill_left)
    assert mean_redness(scene, "left") > mean_redness(scene, "right")
    heights = scene.nodes["/vehicle/pressure_left"].batched_scales[:, 2]
    assert heights.shape == (CELLS,) and heights.min() > 0
    assert scene.nodes["/vehicle/turn_centre"].visible
    np.testing.assert_allclose(scene.nodes["/vehicle/turn_centre"].position[:2],
                               downhill_left.turn_centre, rtol=1e-6)
    np.testing.assert_allclose(scene.nodes["/vehicle"].wxyz,
                               vehicle_orientation(downhill_left.slope, downhill_left.heading))
    forces = scene.nodes["/vehicle/forces"].points
    assert forces.shape == (6, 2, 3)
    assert forces[1, 1, 1] > forces[1, 0, 1]  # the right (outer) track's thrust points forward

    downhill_right, _ = scene_state(VEHICLE, SOIL, sample(12, -90, curvature=0.02))
    scene.show(downhill_right)
    assert mean_redness(scene, "right") > mean_redness(scene, "left")  # the load split flipped

    straight, _ = scene_state(VEHICLE, SOIL, sample())
    scene.show(straight)
    assert not scene.nodes["/vehicle/turn_centre"].visible
    assert not scene.nodes["/vehicle/instant_centre_left"].visible
    np.testing.assert_array_equal(scene.nodes["/vehicle/pressure_left"].batched_colors,
                                  scene.nodes["/vehicle/pressure_right"].batched_colors)
    scene.remove()
    assert not scene.nodes


def trace(seconds: float = 4.0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Heading sweeping from −90° to +90° on a 10° slope, in a left turn."""
    t = np.linspace(0.0, seconds, 41)
    return t, {"slope": np.full(t.size, math.radians(10)),
               "heading": np.radians(np.linspace(-90, 90, t.size)),
               "vehicle_speed": np.full(t.size, 4.0), "curvature": np.full(t.size, 0.02)}


def test_a_finished_run_is_scrubbed_and_a_running_one_followed() -> None:
    hub = LiveHub()
    runs = {1: RunInfo(1, VEHICLE, SOIL, live=False), 2: RunInfo(2, VEHICLE, SOIL, live=True),
            4: RunInfo(4, VEHICLE, SOIL, live=False)}

    def load_run(run_id: int) -> RunInfo:
        return runs[run_id]

    view = View3D(load_run, lambda run_id: trace(4.0 if run_id == 1 else 9.0), hub,
                  host="127.0.0.1", port=0, console_url="http://127.0.0.1:8000/console/")
    try:
        view.show_run(1)
        assert view.port and view.run.run_id == 1
        slider = view._gui["time"]
        assert (slider.min, slider.max, slider.disabled) == (0.0, 4.0, False)
        assert "(http://127.0.0.1:8000/console/#/runs/1)" in view._gui["title"].content
        first: SceneState = view.vehicle_scene.state
        assert first.time == pytest.approx(4.0)  # the end of the run
        assert first.normal_load.left > first.normal_load.right  # heading +90°
        slider.value = 0.0  # as dragging it in the browser does: the scene follows
        state = view.vehicle_scene.state
        assert state.time == pytest.approx(0.0) and state.normal_load.right > state.normal_load.left
        assert mean_redness(view.vehicle_scene, "right") > mean_redness(view.vehicle_scene, "left")

        with pytest.raises(KeyError):
            view.show_run(3)

        view.show_run(2)  # running: follows the live hub
        assert view._gui["time"].disabled
        t = np.arange(50) / 1000.0
        frame = {name: np.full(t.size, value) for name, value in sample(8, 45, 3.0, 0.01).items()}
        hub.publish(2, {"type": "frame", "run_id": 2, "time": t, "channels": frame})
        eventually(lambda: view.vehicle_scene.state is not None
                   and view.vehicle_scene.state.heading == pytest.approx(math.radians(45)),
                   10.0, interval=0.02, message="the 3D view did not follow the live frame")
        hub.publish(2, {"type": "end", "run_id": 2, "state": "completed"})
        eventually(lambda: not view.run.live and not view._gui["time"].disabled, 10.0,
                   interval=0.02, message="the 3D view did not end the live run")
        assert view._gui["time"].max == pytest.approx(9.0)  # the ended run's range
        view.show_run(4)
        view.show_run(1)  # a shorter run after a longer one: its own range, not the last one's
        assert (slider.min, slider.max, slider.value) == (0.0, 4.0, 4.0)
    finally:
        view.stop()
    assert not [t for t in threading.enumerate() if t.name == "view3d-run2"]
