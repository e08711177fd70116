"""The 3D vehicle view of the console: viser on its own port, one shared scene.

The scene shows the vehicle of one run on its slope, from the run's trace (slope, heading,
vehicle speed, curvature at one instant) and the steady-turn model of ``core.road_load``:

- the slope (a grid tilted by the slope angle, an arrow uphill) and the vehicle on it: hull, both
  tracks, the heading arrow; the body turned by the heading (0 faces uphill, counter-clockwise);
- the turning centre (at x = −1/κ, d ahead of the centre of mass) and each track's
  instantaneous centre (A_i outboard of its track, at the turning centre's y);
- the ground pressure along each track (Eqs. 25–26, Figure 4B) as bars whose height and colour
  follow the pressure, on one colour scale for both tracks (so the load split shows);
- thrust (green), compaction resistance (red) and lateral ground force (orange) per track.

``View3D`` runs the viser server: a run that is running is followed live through the live hub;
a finished run gets a time slider (scrub) and a play button. The console selects the run
(``POST /api/console/view3d``); everyone looking at the view sees the same run.

One piece, though long: the scene, its geometry and the viser server's callbacks share the
scene handles; apart, each half would be unreadable without the other.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from matplotlib import colormaps

from core.pair import Pair
from core.params import G, SoilParams, VehicleParams
from core.road_load import (
    SteadyTurn,
    longitudinal_pressure_offset,
    normal_loads,
    solve_steady_turn,
)
from core.terramechanics import pressure

logger = logging.getLogger(__name__)

STATE_CHANNELS = ("slope", "heading", "vehicle_speed", "curvature")
CELLS = 32  # pressure cells along each track
MIN_SPEED = 0.1  # m/s: below this the vehicle stands (no steady turn to solve)
FORCE_ARROW = 3.0  # m of arrow for a tenth of the vehicle's weight
PRESSURE_HEIGHT = 0.5  # m of bar at the reference pressure (the level-ground mean)
COLOUR_SCALE = (0.4, 1.6)  # colours span these multiples of the reference pressure
LIVE_RATE_HZ = 20.0  # what the live follower subscribes to
LIVE_PERIOD = 0.1  # s between scene updates while following a run
SCRUB_POINTS = 2000  # samples of a finished run's trace for the slider
COLOURMAP = "turbo"

# ---------------------------------------------------------------------------------------------
# the state of the scene (pure computation)


@dataclass(frozen=True)
class SceneState:
    """What the scene shows at one instant, SI, in the body frame (x right, y forward, z up,
    origin at the middle of the ground contact)."""

    time: float  # s since the run started
    slope: float  # rad
    heading: float  # rad, 0 uphill, counter-clockwise
    speed: float  # m/s
    curvature: float  # 1/m, + = left
    normal_load: Pair  # N per track
    pressure_centre_offset: float  # y0, m behind mid-track
    positions: np.ndarray  # y of the pressure cells along the track, m
    pressure: Pair  # Pa at ``positions``, an array per track
    turn_centre: tuple[float, float] | None  # (x, y), None when driving straight or standing
    instant_centres: Pair | None  # per track (x, y)
    thrust: Pair  # N, the ground's longitudinal force on each track (+ forward)
    resistance: Pair  # N, compaction resistance per track (acts backwards)
    lateral_force: Pair  # N, the ground's lateral force on each track (+ right)
    note: str  # "" or why the turn model was not used (standing, no steady state)


def track_positions(contact_length: float, cells: int = CELLS) -> np.ndarray:
    """Cell centres along a track, rear (−L/2) to front (+L/2), m."""
    edges = np.linspace(-contact_length / 2, contact_length / 2, cells + 1)
    return 0.5 * (edges[:-1] + edges[1:])


def _sample_value(sample: Mapping[str, float], name: str) -> float:
    value = sample.get(name)
    if value is None or not math.isfinite(float(value)):
        raise ValueError(f"sample.{name}: must be a finite number, got {value!r}")
    return float(value)


def scene_state(
    vehicle: VehicleParams,
    soil: SoilParams,
    sample: Mapping[str, float],
    *,
    time: float = 0.0,
    previous: SteadyTurn | None = None,
) -> tuple[SceneState, SteadyTurn | None]:
    """The scene at one trace sample (``slope``, ``heading``, ``vehicle_speed``, ``curvature``).

    Solves the steady turn (warm-started from ``previous``) and returns the state and the turn
    (None when the vehicle stands or no steady state exists; then the normal loads and the
    centre of pressure come from Eqs. 19 and 22 alone). ValueError for a missing or non-finite
    value in ``sample``.
    """
    slope, heading = _sample_value(sample, "slope"), _sample_value(sample, "heading")
    speed, curvature = _sample_value(sample, "vehicle_speed"), _sample_value(sample, "curvature")
    turn: SteadyTurn | None = None
    note = "standing" if speed < MIN_SPEED else ""
    if not note:
        turn = solve_steady_turn(vehicle, soil, slope=slope, heading=heading, speed=speed,
                                 curvature=curvature, initial=previous)
        if not turn.converged:
            note, turn = f"no steady state: {turn.reason}", None
    if turn is not None:
        loads, y0 = turn.normal_load, turn.pressure_centre_offset
    else:
        moving = speed if speed >= MIN_SPEED else 0.0
        loads = normal_loads(vehicle, slope, heading, moving, curvature if moving else 0.0)
        y0 = longitudinal_pressure_offset(vehicle, slope, heading, moving,
                                          curvature if moving else 0.0)
    length, width = vehicle.contact_length, vehicle.track_width
    y0 = float(np.clip(y0, -0.499 * length, 0.499 * length))  # tipping: keep it on the track
    positions = track_positions(length)
    profile = Pair(*(np.asarray(pressure(positions, max(load, 0.0), y0, length, width))
                     for load in loads))
    zero = Pair(0.0, 0.0)
    state = SceneState(
        time=float(time), slope=slope, heading=heading, speed=speed, curvature=curvature,
        normal_load=Pair(float(loads[0]), float(loads[1])), pressure_centre_offset=y0,
        positions=positions, pressure=profile,
        turn_centre=_turn_centre(turn), instant_centres=_instant_centres(turn, vehicle),
        thrust=turn.thrust if turn else zero,
        resistance=turn.compaction_resistance if turn else zero,
        lateral_force=turn.lateral_force if turn else zero,
        note=note,
    )
    return state, turn


def _turn_centre(turn: SteadyTurn | None) -> tuple[float, float] | None:
    if turn is None or turn.curvature == 0 or not math.isfinite(turn.turn_centre_offset):
        return None
    return -1.0 / turn.curvature, turn.turn_centre_offset


def _instant_centres(turn: SteadyTurn | None, vehicle: VehicleParams) -> Pair | None:
    """Each track's instantaneous centre: A_i outboard of its centreline, at y = d."""
    centre = _turn_centre(turn)
    if centre is None or turn is None:
        return None
    a_left, a_right = turn.instant_centre_offset
    if not (math.isfinite(a_left) and math.isfinite(a_right)):
        return None
    half = vehicle.track_gauge / 2
    return Pair((-half - a_left, centre[1]), (half + a_right, centre[1]))


def reference_pressure(vehicle: VehicleParams) -> float:
    """Mean ground pressure of one track on level ground, m·g/(2·b·L), Pa: the colour scale's
    midpoint (so the same load split always gets the same colours)."""
    return vehicle.mass * G / (2 * vehicle.track_width * vehicle.contact_length)


def pressure_colours(values: np.ndarray, reference: float) -> np.ndarray:
    """RGB (uint8, one row per value) of pressures on one scale: COLOUR_SCALE times the
    reference pressure, blue (low) to red (high), clipped at both ends."""
    if not (math.isfinite(reference) and reference > 0):
        raise ValueError(f"reference: must be a positive pressure in Pa, got {reference!r}")
    low, high = COLOUR_SCALE[0] * reference, COLOUR_SCALE[1] * reference
    level = np.clip((np.asarray(values, dtype=float) - low) / (high - low), 0.0, 1.0)
    rgba = colormaps[COLOURMAP](level)
    return np.round(np.asarray(rgba)[:, :3] * 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------------
# the scene (viser nodes)


def _wxyz_x(angle: float) -> np.ndarray:
    return np.array([math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0])


def _wxyz_z(angle: float) -> np.ndarray:
    return np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])


def _quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def vehicle_orientation(slope: float, heading: float) -> np.ndarray:
    """wxyz of the body on the slope: tilted about world x (uphill is world +y), then turned by
    the heading about the slope's normal."""
    return _quat_multiply(_wxyz_x(slope), _wxyz_z(heading))


def _unit_box() -> tuple[np.ndarray, np.ndarray]:
    """A 1 m cube standing on z = 0 (so a z scale is a bar's height)."""
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (0.0, 1.0)])
    faces = np.array([
        [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
        [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],
    ])
    return corners, faces


SIDES = ("left", "right")


class VehicleScene:
    """The nodes of one vehicle on ``scene`` (a viser ``SceneApi``); ``show`` moves them.

    Node names: ``/slope``, ``/slope/grid``, ``/slope/uphill``, ``/vehicle`` (the body frame),
    ``/vehicle/hull``, ``/vehicle/track_left|right``, ``/vehicle/heading``,
    ``/vehicle/pressure_left|right`` (bars), ``/vehicle/turn_centre``,
    ``/vehicle/turn_radius``, ``/vehicle/instant_centre_left|right``, ``/vehicle/forces``.
    """

    def __init__(self, scene: Any, vehicle: VehicleParams) -> None:
        self.scene, self.vehicle = scene, vehicle
        self.reference = reference_pressure(vehicle)
        self.state: SceneState | None = None
        self.nodes: dict[str, Any] = {}
        self._build()

    def _add(self, name: str, handle: Any) -> Any:
        self.nodes[name] = handle
        return handle

    def _build(self) -> None:
        v, scene = self.vehicle, self.scene
        half, length, width = v.track_gauge / 2, v.contact_length, v.track_width
        track_height = self.track_height = min(0.9, 0.45 * v.cg_height + 0.2)
        self._add("/slope", scene.add_frame("/slope", show_axes=False))
        self._add("/slope/grid", scene.add_grid(
            "/slope/grid", width=160.0, height=160.0, cell_size=1.0, section_size=10.0,
            plane_color=(222, 214, 196), plane_opacity=0.5))
        self._add("/slope/uphill", scene.add_arrows(
            "/slope/uphill", np.array([[[half + 3.0, 0.0, 0.02], [half + 3.0, 3.0, 0.02]]]),
            (120, 120, 120), shaft_radius=0.05, head_radius=0.15, head_length=0.4))
        self._add("/slope/uphill_label", scene.add_label(
            "/slope/uphill_label", "uphill", position=(half + 3.0, 3.4, 0.05)))
        self._add("/vehicle", scene.add_frame("/vehicle", show_axes=False))
        for side, x in zip(SIDES, (-half, half), strict=True):
            self._add(f"/vehicle/track_{side}", scene.add_box(  # wire: the bars show through
                f"/vehicle/track_{side}", color=(40, 40, 40), wireframe=True,
                dimensions=(width, length * 1.08, track_height),
                position=(x, 0.0, track_height / 2)))
        hull_width = max(v.track_gauge - 1.4 * width, 0.5)
        hull_height = max(1.6 * v.cg_height - track_height * 0.5, 0.6)
        self._add("/vehicle/hull", scene.add_box(
            "/vehicle/hull", color=(96, 110, 82), opacity=0.55,
            dimensions=(hull_width, length * 1.15, hull_height),
            position=(0.0, 0.0, track_height * 0.5 + hull_height / 2)))
        top = track_height * 0.5 + hull_height
        self._add("/vehicle/heading", scene.add_arrows(
            "/vehicle/heading", np.array([[[0.0, 0.0, top + 0.1], [0.0, length, top + 0.1]]]),
            (45, 45, 45), shaft_radius=0.04, head_radius=0.14, head_length=0.45))
        vertices, faces = _unit_box()
        cell = length / CELLS
        positions = track_positions(length)
        for side, x in zip(SIDES, (-half, half), strict=True):
            self._add(f"/vehicle/pressure_{side}", scene.add_batched_meshes_simple(
                f"/vehicle/pressure_{side}", vertices, faces,
                batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (CELLS, 1)),
                batched_positions=np.column_stack(
                    [np.full(CELLS, x), positions, np.zeros(CELLS)]),
                batched_scales=np.tile([width * 0.9, cell, 0.01], (CELLS, 1)),
                batched_colors=np.zeros((CELLS, 3), dtype=np.uint8), lod="off"))
        self._add("/vehicle/turn_centre", scene.add_icosphere(
            "/vehicle/turn_centre", radius=0.5, color=(200, 30, 160), visible=False))
        self._add("/vehicle/turn_radius", scene.add_line_segments(
            "/vehicle/turn_radius", np.zeros((1, 2, 3)), (200, 30, 160), thickness=0.05,
            visible=False))
        for side in SIDES:
            self._add(f"/vehicle/instant_centre_{side}", scene.add_icosphere(
                f"/vehicle/instant_centre_{side}", radius=0.18, color=(240, 170, 0),
                visible=False))
        self._add("/vehicle/forces", scene.add_arrows(
            "/vehicle/forces", np.zeros((6, 2, 3)), np.zeros((6, 3), dtype=np.uint8),
            shaft_radius=0.06, head_radius=0.16, head_length=0.35))

    def remove(self) -> None:
        """Take the vehicle and its slope off the scene (the children go with them)."""
        for name in ("/slope", "/vehicle"):
            self.nodes[name].remove()
        self.nodes.clear()

    def show(self, state: SceneState) -> None:
        """Move and colour the nodes to ``state``."""
        v = self.vehicle
        self.nodes["/slope"].wxyz = _wxyz_x(state.slope)
        self.nodes["/vehicle"].wxyz = vehicle_orientation(state.slope, state.heading)
        cell = v.contact_length / CELLS
        for side, values in zip(SIDES, state.pressure, strict=True):
            bars = self.nodes[f"/vehicle/pressure_{side}"]
            heights = np.maximum(values / self.reference * PRESSURE_HEIGHT, 0.01)
            bars.batched_scales = np.column_stack(
                [np.full(CELLS, v.track_width * 0.9), np.full(CELLS, cell), heights])
            bars.batched_colors = pressure_colours(values, self.reference)
        self._show_centres(state)
        scale = FORCE_ARROW / (0.1 * v.mass * G)
        self.nodes["/vehicle/forces"].points = self._force_arrows(state, scale)
        self.nodes["/vehicle/forces"].colors = np.array(
            [[40, 170, 60]] * 2 + [[210, 40, 40]] * 2 + [[240, 140, 0]] * 2, dtype=np.uint8)
        self.state = state

    def _show_centres(self, state: SceneState) -> None:
        centre, instants = state.turn_centre, state.instant_centres
        shown = centre is not None
        self.nodes["/vehicle/turn_centre"].visible = shown
        self.nodes["/vehicle/turn_radius"].visible = shown
        if centre is not None:
            self.nodes["/vehicle/turn_centre"].position = (centre[0], centre[1], 0.3)
            self.nodes["/vehicle/turn_radius"].points = np.array(
                [[[0.0, 0.0, 0.3], [centre[0], centre[1], 0.3]]])
        for side, point in zip(SIDES, instants or (None, None), strict=True):
            node = self.nodes[f"/vehicle/instant_centre_{side}"]
            node.visible = point is not None
            if point is not None:
                node.position = (point[0], point[1], 0.2)

    def _force_arrows(self, state: SceneState, scale: float) -> np.ndarray:
        """Six arrows above the tracks, left track first: thrust from the track's middle
        (forward +), resistance from its rear end (backwards), lateral force (right +)."""
        half, rear = self.vehicle.track_gauge / 2, -self.vehicle.contact_length / 2
        top = self.track_height
        arrows = []
        for forces, direction, y, z in ((state.thrust, (0.0, 1.0, 0.0), 0.0, top + 0.15),
                                        (state.resistance, (0.0, -1.0, 0.0), rear, top + 0.15),
                                        (state.lateral_force, (1.0, 0.0, 0.0), 0.0, top + 0.4)):
            for x, force in zip((-half, half), forces, strict=True):
                start = np.array([x, y, z])
                arrows.append([start, start + np.array(direction) * force * scale])
        return np.array(arrows, dtype=float)


def describe(state: SceneState, reference: float) -> str:
    """The numbers beside the scene, as Markdown (``reference``: the colour scale's pressure)."""
    lines = [
        f"**t = {state.time:.2f} s** · v = {state.speed:.2f} m/s · "
        f"κ = {state.curvature:.4f} 1/m · slope {math.degrees(state.slope):.1f}° · "
        f"heading {math.degrees(state.heading):.1f}°",
        "",
        "| | left | right |",
        "|---|---|---|",
    ]
    for label, pair, digits in (("normal load", state.normal_load, 1), ("thrust", state.thrust, 2),
                                ("resistance", state.resistance, 2),
                                ("lateral", state.lateral_force, 2)):
        lines.append(f"| {label}, kN | {pair[0] / 1e3:.{digits}f} | {pair[1] / 1e3:.{digits}f} |")
    lines += [
        "",
        f"centre of pressure {state.pressure_centre_offset * 1000:.0f} mm behind mid-track",
    ]
    if state.turn_centre is not None:
        lines.append(f"· turning centre {abs(state.turn_centre[0]):.1f} m "
                     f"{'left' if state.turn_centre[0] < 0 else 'right'}, "
                     f"{state.turn_centre[1]:+.2f} m ahead")
    if state.note:
        lines.append(f"\n_{state.note}_")
    low, high = (f * reference / 1e3 for f in COLOUR_SCALE)
    lines.append("\n_arrows: green thrust, red compaction resistance, orange lateral force "
                 "(3 m = 10 % of the weight) · bars: ground pressure along each track, height "
                 f"and colour on one scale (blue ≤ {low:.0f} kPa, red ≥ {high:.0f} kPa) · "
                 "magenta: turning centre · amber: each track's instantaneous centre_")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# the server


@dataclass(frozen=True)
class RunInfo:
    """What the view needs of a run."""

    run_id: int
    vehicle: VehicleParams
    soil: SoilParams
    live: bool  # queued or running: follow it through the live hub


class View3D:
    """The viser server showing one run at a time to everyone connected.

    ``load_run(run_id) -> RunInfo`` (KeyError: unknown run) and ``load_trace(run_id) ->
    (time, {channel: values})`` come from the storage; ``hub`` is the live hub
    (``app.live.LiveHub``) for runs that are running.
    """

    def __init__(
        self,
        load_run: Callable[[int], RunInfo],
        load_trace: Callable[[int], tuple[np.ndarray, dict[str, np.ndarray]]],
        hub: Any,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        console_url: str | None = None,
    ) -> None:
        self._load_run, self._load_trace, self.hub = load_run, load_trace, hub
        self.console_url = console_url  # the console's address: a link back to the run
        self.host, self.requested_port = host, port
        self.server: Any = None
        self.vehicle_scene: VehicleScene | None = None
        self.run: RunInfo | None = None
        self.time: np.ndarray = np.zeros(0)
        self.samples: dict[str, np.ndarray] = {}
        self._turn: SteadyTurn | None = None
        self._lock = threading.RLock()
        self._follower: threading.Thread | None = None
        self._stop_follow = threading.Event()
        self._playing = threading.Event()
        self._gui: dict[str, Any] = {}

    # -- life cycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Start the viser server (idempotent)."""
        import viser  # heavy: only when someone opens the view

        with self._lock:
            if self.server is not None:
                return
            self.server = viser.ViserServer(host=self.host, port=self.requested_port,
                                            label="trackbench 3D view", verbose=False)
            self.server.scene.set_up_direction("+z")
            camera = self.server.initial_camera
            camera.position = (-6.5, -7.5, 5.0)
            camera.look_at = (0.0, 0.0, 0.3)
            self._build_gui()
            threading.Thread(target=self._play_loop, name="view3d-play", daemon=True).start()

    @property
    def port(self) -> int | None:
        return None if self.server is None else int(self.server.get_port())

    def stop(self) -> None:
        self._stop_follow.set()
        self._playing.clear()
        if self._follower is not None:  # a live run's follower ends within one hub wait
            self._follower.join(timeout=5)
        with self._lock:
            server, self.server = self.server, None
        if server is not None:
            server.stop()

    # -- GUI ----------------------------------------------------------------------------------

    def _build_gui(self) -> None:
        gui = self.server.gui
        self._gui["title"] = gui.add_markdown("**No run selected.** Open one from the console "
                                              "(run page → 3D view) or enter its id.")
        self._gui["run"] = gui.add_number("Run", 1, min=1, step=1)
        show = gui.add_button("Show run")
        show.on_click(lambda _: self._show_from_gui())
        self._gui["time"] = gui.add_slider("Time (s)", 0.0, 1.0, 0.01, 0.0, disabled=True)
        self._gui["time"].on_update(lambda _: self._scrub())
        play = gui.add_button("Play / pause", disabled=True)
        play.on_click(lambda _: self._toggle_play())
        self._gui["play"] = play
        self._gui["numbers"] = gui.add_markdown("")

    def _show_from_gui(self) -> None:
        try:
            self.show_run(int(self._gui["run"].value))
        except (KeyError, ValueError) as exc:
            self._gui["title"].content = f"**{exc}**"

    def _toggle_play(self) -> None:
        if self._playing.is_set():
            self._playing.clear()
        else:
            self._playing.set()

    def _play_loop(self) -> None:
        """While playing, advance the slider in real time (10 updates per second)."""
        while True:
            time.sleep(LIVE_PERIOD)
            with self._lock:
                if self.server is None:
                    return
                slider = self._gui.get("time")
            if not self._playing.is_set() or slider is None or slider.disabled:
                continue
            value = slider.value + LIVE_PERIOD
            if value > slider.max:
                value = slider.min
            slider.value = min(value, slider.max)  # on_update scrubs

    # -- what is shown ------------------------------------------------------------------------

    def show_run(self, run_id: int) -> RunInfo:
        """Show run ``run_id``: followed live if it is running, else scrubbable over its trace.

        KeyError for an unknown run; ValueError if its profile cannot be read."""
        self.start()
        run = self._load_run(run_id)
        self._stop_follow.set()
        if self._follower is not None:
            self._follower.join(timeout=2)
        with self._lock:
            self.run, self._turn = run, None
            if self.vehicle_scene is None or self.vehicle_scene.vehicle != run.vehicle:
                if self.vehicle_scene is not None:
                    self.vehicle_scene.remove()
                self.vehicle_scene = VehicleScene(self.server.scene, run.vehicle)
            self._gui["run"].value = run_id
        self._set_time_range(0.0, 1.0, 0.0)  # never the last run's range
        if run.live:
            self._follow(run)
        else:
            self._load_finished(run)
        return run

    def _set_time_range(self, low: float, high: float, value: float) -> None:
        """The time slider over [low, high] at value, whatever range it had before."""
        with self._lock:
            slider = self._gui["time"]
            slider.min, slider.max = min(low, slider.min), max(high, slider.max)  # never crossed
            slider.value = value
            slider.min, slider.max = low, high

    def _title(self, run_id: int, text: str) -> str:
        """The panel's title: the run, what the view does with it, a link back to the console."""
        link = (f" [Back to run {run_id} in the console]({self.console_url}#/runs/{run_id})"
                if self.console_url else "")
        return f"**Run {run_id}** {text}{link}"

    def show_sample(self, sample: Mapping[str, float], t: float) -> SceneState | None:
        """Put one trace sample on the scene; None (and nothing changes) for a bad sample."""
        with self._lock:
            run, scene = self.run, self.vehicle_scene
            if run is None or scene is None:
                return None
            try:
                state, self._turn = scene_state(run.vehicle, run.soil, sample, time=t,
                                                previous=self._turn)
            except ValueError:
                return None
            scene.show(state)
            self._gui["numbers"].content = describe(state, scene.reference)
            return state

    def _load_finished(self, run: RunInfo) -> None:
        self._playing.clear()
        try:
            t, channels = self._load_trace(run.run_id)
        except ValueError as exc:  # no trace yet
            with self._lock:
                self._gui["title"].content = self._title(run.run_id, f": {exc}")
            return
        with self._lock:
            self.time, self.samples = t, channels
            if t.size:
                end = float(t[-1])
                self._set_time_range(float(t[0]), max(end, float(t[0]) + 0.01), end)
                self._gui["time"].disabled = False
                self._gui["play"].disabled = False
            self._gui["title"].content = self._title(
                run.run_id, "(finished): drag the time slider or press play.")
        if t.size:
            self._scrub()

    def _scrub(self) -> None:
        with self._lock:
            if self.time.size == 0 or self.run is None or self.run.live:
                return
            t = float(self._gui["time"].value)
            i = int(np.clip(np.searchsorted(self.time, t), 0, self.time.size - 1))
            sample = {name: float(values[i]) for name, values in self.samples.items()}
            moment = float(self.time[i])
        self.show_sample(sample, moment)

    def _follow(self, run: RunInfo) -> None:
        with self._lock:
            self._gui["time"].disabled = True
            self._gui["play"].disabled = True
            self._gui["title"].content = self._title(run.run_id, "(live): following the bench.")
        self._stop_follow = threading.Event()
        subscription = self.hub.subscribe(run.run_id, rate_hz=LIVE_RATE_HZ,
                                          channels=STATE_CHANNELS)
        self._follower = threading.Thread(
            target=self._follow_loop, args=(run, subscription, self._stop_follow),
            name=f"view3d-run{run.run_id}", daemon=True)
        self._follower.start()

    def _follow_loop(self, run: RunInfo, subscription: Any, stop: threading.Event) -> None:
        """Take the newest sample every LIVE_PERIOD; at the run's end, switch to scrubbing."""
        ended = False
        try:
            while not stop.is_set() and not ended:
                latest = None
                while (message := subscription.get_nowait()) is not None:
                    if message.get("type") == "frame" and message["time"]:
                        latest = message
                    elif message.get("type") == "end":
                        ended = True
                if latest is not None:
                    sample = {n: v[-1] for n, v in latest["channels"].items()}
                    self.show_sample(sample, latest["time"][-1])
                stop.wait(LIVE_PERIOD)
        finally:
            subscription.close()
        if ended and not stop.is_set():
            finished = RunInfo(run.run_id, run.vehicle, run.soil, live=False)
            with self._lock:
                self.run = finished
            self._load_finished(finished)


def storage_loaders(
    engine: Any,
) -> tuple[Callable[[int], RunInfo], Callable[[int], tuple[np.ndarray, dict[str, np.ndarray]]]]:
    """``load_run`` and ``load_trace`` for ``View3D`` on the server's database."""
    from app.storage import FINAL_STATES, Run, make_sessionmaker, read_trace
    from core.profiles import ProfileError, profile_from_dict

    sessions = make_sessionmaker(engine)

    def load_run(run_id: int) -> RunInfo:
        with sessions() as session:
            run = session.get(Run, run_id)
            if run is None:
                raise KeyError(f"run {run_id} not found")
            try:
                profile = profile_from_dict(run.profile_version.spec)
            except ProfileError as exc:
                raise ValueError(f"run {run_id}: its profile cannot be read: {exc}") from exc
            return RunInfo(run_id, profile.vehicle.to_params(), profile.soil.to_params(),
                           live=run.state not in FINAL_STATES)

    def load_trace(run_id: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        data = read_trace(engine, run_id, list(STATE_CHANNELS), points=SCRUB_POINTS)
        return data.time, {name: data.channels[name] for name in STATE_CHANNELS}

    return load_run, load_trace
