"""The parameter sweeps behind the paper's Figure 6 (§3): steady turns of the 38 t vehicle.

Two sweeps, each a family of curves solved with ``solve_steady_turn`` (Eq. 30):

- ``sweep_heading`` (panels A–E, K, L): fixed speed and curvature, one curve per slope gamma,
  heading theta on the x-axis (the paper's "steering angle" is the heading on the slope).
- ``sweep_speed`` (panels F–J, M, N): fixed slope and heading, one curve per turn radius R
  (left turns, curvature +1/R), speed on the x-axis.

Each point becomes one row (a plain dict), SI units throughout:

======================  =======  ==========================================================
column                  unit     meaning
======================  =======  ==========================================================
slope, heading          rad      operating point (gamma, theta)
speed                   m/s      of the centre of mass
curvature, radius       1/m, m   + = left turn
converged, reason       –        a physical steady state was found; why not otherwise
d                       m        turning centre ahead (+) of the centre of mass
side_slip               rad      beta, centre-of-mass velocity to the right of the heading
A_inner, A_outer        m        instantaneous-centre offset of each track, outboard positive
slip_inner, slip_outer  1        slip ratio (Eq. 15), > 0 driving, < 0 skidding
normal_inner, _outer    N        track normal load (Eq. 19)
torque_inner, _outer    N·m      sprocket torque, + driving: the load the bench must present
sprocket_speed_inner,   rad/s    sprocket speed
sprocket_speed_outer
======================  =======  ==========================================================

Where ``converged`` is False the physical columns are NaN: they are gaps in the figure.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from types import MappingProxyType
from typing import NamedTuple

from core.params import SoilParams, VehicleParams
from core.road_load import SteadyTurn, solve_steady_turn

# The paper's operating points (§3.1, §3.2) and the grids we chose for its curves.
HEADING_SWEEP_SPEED = 3.0  # m/s
HEADING_SWEEP_CURVATURE = 1.0 / 30.0  # 1/m, a 30 m left turn
SPEED_SWEEP_SLOPE = math.radians(10.0)
SPEED_SWEEP_HEADING = math.radians(10.0)
SLOPES = tuple(math.radians(g) for g in (0.0, 5.0, 10.0, 15.0, 20.0))
HEADINGS = tuple(math.radians(5.0 * i) for i in range(37))  # 0° … 180°
RADII = (20.0, 30.0, 50.0, 100.0, 200.0)  # m
SPEEDS = tuple(1.0 + 0.5 * i for i in range(19))  # 1 … 10 m/s

RESULT_COLUMNS = (
    "d",
    "side_slip",
    "A_inner",
    "A_outer",
    "slip_inner",
    "slip_outer",
    "normal_inner",
    "normal_outer",
    "torque_inner",
    "torque_outer",
    "sprocket_speed_inner",
    "sprocket_speed_outer",
)
COLUMNS = ("slope", "heading", "speed", "curvature", "radius", "converged", "reason")
COLUMNS += RESULT_COLUMNS

Progress = Callable[[], object]


class Sweep(NamedTuple):
    """Which column runs along the x-axis and which one tells the curves apart."""

    x: str
    curve: str


SWEEPS = MappingProxyType({"heading": Sweep("heading", "slope"), "speed": Sweep("speed", "radius")})


class Panel(NamedTuple):
    """One panel of Figure 6: what to plot (plotted value = SI value × scale)."""

    sweep: str
    column: str
    ylabel: str
    title: str  # the paper's caption
    scale: float = 1.0
    secondary: tuple[str, str] | None = None  # (column, ylabel) drawn small below, same scale


# Figure 6's caption, panel by panel, as printed.
_ANGLES = "under different inclination angles and steering angles"
_SPEEDS = "under different speeds and steering radii"
_CAPTION = {
    "A": f"Longitudinal offset of the turning center {_ANGLES}",
    "B": f"Instantaneous lateral offset of the turning center of the inner track {_ANGLES}",
    "C": f"Instantaneous lateral offset of the turning center of the outer track {_ANGLES}",
    "D": f"Ground slip ratio of the inner track {_ANGLES}",
    "E": f"Ground slip ratio of the outer track {_ANGLES}",
    "F": "Longitudinal offset of the steering center under different steering radii and speeds",
    "G": f"Inner steering center lateral offset {_SPEEDS}",
    "H": f"Outer steering center lateral offset {_SPEEDS}",
    "I": f"Ground slip ratio of the inner track {_SPEEDS}",
    "J": f"Ground slip ratio of the outer track {_SPEEDS}",
    "K": f"Inner drive wheel load {_ANGLES} conditions",
    "L": f"Outer drive wheel load {_ANGLES} conditions",
    "M": f"Inner drive wheel load {_SPEEDS} conditions",
    "N": f"Outer drive wheel load {_SPEEDS} conditions",
}
_D = "turning-centre offset d (m, + ahead of CG)"
_A_IN = "inner-track IC offset A (m, + outboard)"
_A_OUT = "outer-track IC offset A (m, + outboard)"
_SLIP_IN = "inner-track slip ratio (1, + driving)"
_SLIP_OUT = "outer-track slip ratio (1, + driving)"
_T_IN = "inner sprocket torque (kN·m, + driving)"
_T_OUT = "outer sprocket torque (kN·m, + driving)"
_N_IN = ("normal_inner", "inner normal load (kN)")
_N_OUT = ("normal_outer", "outer normal load (kN)")

# "Drive wheel load" is the sprocket torque the bench's load motor presents; the track's normal
# load (what §3.3 reasons with) is drawn below it.
PANELS = MappingProxyType(
    {
        "A": Panel("heading", "d", _D, _CAPTION["A"]),
        "B": Panel("heading", "A_inner", _A_IN, _CAPTION["B"]),
        "C": Panel("heading", "A_outer", _A_OUT, _CAPTION["C"]),
        "D": Panel("heading", "slip_inner", _SLIP_IN, _CAPTION["D"]),
        "E": Panel("heading", "slip_outer", _SLIP_OUT, _CAPTION["E"]),
        "F": Panel("speed", "d", _D, _CAPTION["F"]),
        "G": Panel("speed", "A_inner", _A_IN, _CAPTION["G"]),
        "H": Panel("speed", "A_outer", _A_OUT, _CAPTION["H"]),
        "I": Panel("speed", "slip_inner", _SLIP_IN, _CAPTION["I"]),
        "J": Panel("speed", "slip_outer", _SLIP_OUT, _CAPTION["J"]),
        "K": Panel("heading", "torque_inner", _T_IN, _CAPTION["K"], 1e-3, _N_IN),
        "L": Panel("heading", "torque_outer", _T_OUT, _CAPTION["L"], 1e-3, _N_OUT),
        "M": Panel("speed", "torque_inner", _T_IN, _CAPTION["M"], 1e-3, _N_IN),
        "N": Panel("speed", "torque_outer", _T_OUT, _CAPTION["N"], 1e-3, _N_OUT),
    }
)


def sweep_heading(
    vehicle: VehicleParams,
    soil: SoilParams,
    *,
    speed: float,
    curvature: float,
    slopes: Sequence[float],
    headings: Sequence[float],
    progress: Progress | None = None,
) -> list[dict]:
    """Panels A–E, K, L: one curve per slope (rad) over the headings (rad), in that order."""
    _check_grid(slopes=slopes, headings=headings)
    if curvature == 0:
        raise ValueError("curvature: must be non-zero (inner and outer track need a turn), got 0")
    return [
        row
        for slope in slopes
        for row in _curve(
            vehicle,
            soil,
            [dict(slope=slope, heading=h, speed=speed, curvature=curvature) for h in headings],
            progress,
        )
    ]


def sweep_speed(
    vehicle: VehicleParams,
    soil: SoilParams,
    *,
    slope: float,
    heading: float,
    radii: Sequence[float],
    speeds: Sequence[float],
    progress: Progress | None = None,
) -> list[dict]:
    """Panels F–J, M, N: one curve per left-turn radius (m) over the speeds (m/s)."""
    _check_grid(radii=radii, speeds=speeds)
    for radius in radii:
        if not radius > 0 or math.isinf(radius):
            raise ValueError(f"radii: each turn radius must be finite and > 0 m, got {radius!r}")
    return [
        row
        for radius in radii
        for row in _curve(
            vehicle,
            soil,
            [dict(slope=slope, heading=heading, speed=v, curvature=1.0 / radius) for v in speeds],
            progress,
        )
    ]


def _check_grid(**grids: Sequence[float]) -> None:
    for name, grid in grids.items():
        if len(grid) == 0:
            raise ValueError(f"{name}: must hold at least one value, got none")


def _curve(vehicle, soil, points: list[dict], progress: Progress | None) -> list[dict]:
    """Solve the points in order, each warm-started from the last converged one (continuation)."""
    rows, previous = [], None
    for point in points:
        turn = solve_steady_turn(vehicle, soil, initial=previous, **point)
        if turn.converged:
            previous = turn
        rows.append(_row(turn))
        if progress is not None:
            progress()
    return rows


def _row(turn: SteadyTurn) -> dict:
    """One table row; inner is the left track in a left turn."""
    inner, outer = ("left", "right") if turn.curvature > 0 else ("right", "left")
    row = dict(
        slope=turn.slope,
        heading=turn.heading,
        speed=turn.speed,
        curvature=turn.curvature,
        radius=turn.turn_radius,
        converged=turn.converged,
        reason=turn.reason,
        d=turn.turn_centre_offset,
        side_slip=turn.side_slip,
    )
    for prefix, pair in (
        ("A", turn.instant_centre_offset),
        ("slip", turn.slip_ratio),
        ("normal", turn.normal_load),
        ("torque", turn.sprocket_torque),
        ("sprocket_speed", turn.sprocket_speed),
    ):
        row[f"{prefix}_inner"] = float(getattr(pair, inner))
        row[f"{prefix}_outer"] = float(getattr(pair, outer))
    if not turn.converged:
        row.update(dict.fromkeys(RESULT_COLUMNS, math.nan))  # a gap, not a wrong number
    return row
