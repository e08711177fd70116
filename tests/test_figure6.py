"""Figure 6 (paper §3): the trends the paper states in words, checked against our model.

Two coarse sweeps of the 38 t vehicle on the paper's clayey soil, computed once for the module:
heading sweep (v = 3 m/s, 30 m left turn; gamma 0…20°, theta 0…180° every 15°) and speed sweep
(gamma = theta = 10°; R 20…200 m, v 1…9 m/s). Where our model and the paper's words disagree,
the test asserts what our model does and its docstring gives the paper's claim and the reason.
Signs: slip > 0 driving, < 0 skidding; IC offset A outboard positive; d > 0 ahead of the CG;
torque > 0 driving.
"""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from app.figures import write_fig6
from core import figure6
from core.params import PAPER_SOIL, PAPER_VEHICLE
from core.road_load import solve_steady_turn

pytestmark = pytest.mark.unit

SLOPES_DEG = (0, 5, 10, 15, 20)
HEADINGS_DEG = tuple(range(0, 181, 15))
RADII = (20.0, 30.0, 50.0, 100.0, 200.0)
SPEEDS = tuple(float(v) for v in range(1, 10))


@pytest.fixture(scope="module")
def heading_rows() -> list[dict]:
    return figure6.sweep_heading(
        PAPER_VEHICLE,
        PAPER_SOIL,
        speed=3.0,
        curvature=1 / 30,
        slopes=[math.radians(g) for g in SLOPES_DEG],
        headings=[math.radians(t) for t in HEADINGS_DEG],
    )


@pytest.fixture(scope="module")
def speed_rows() -> list[dict]:
    return figure6.sweep_speed(
        PAPER_VEHICLE,
        PAPER_SOIL,
        slope=math.radians(10),
        heading=math.radians(10),
        radii=RADII,
        speeds=SPEEDS,
    )


def by_slope(rows: list[dict], column: str) -> np.ndarray:
    """[slope index, heading index] table of a column of the heading sweep."""
    return np.array([row[column] for row in rows]).reshape(len(SLOPES_DEG), len(HEADINGS_DEG))


def by_radius(rows: list[dict], column: str) -> np.ndarray:
    """[radius index, speed index] table of a column of the speed sweep."""
    return np.array([row[column] for row in rows]).reshape(len(RADII), len(SPEEDS))


def at(degrees: int) -> int:
    return HEADINGS_DEG.index(degrees)


def increasing(values: np.ndarray) -> bool:
    """Strictly increasing over its converged (non-NaN) entries."""
    values = values[~np.isnan(values)]
    return values.size >= 2 and bool(np.all(np.diff(values) > 0))


def decreasing(values: np.ndarray) -> bool:
    return increasing(-values)


# --- the sweeps themselves ---------------------------------------------------------------------


def test_rows_name_the_left_track_inner_in_a_left_turn(heading_rows):
    slope, heading = math.radians(10), math.radians(60)
    turn = solve_steady_turn(
        PAPER_VEHICLE, PAPER_SOIL, slope=slope, heading=heading, speed=3.0, curvature=1 / 30
    )
    row = heading_rows[SLOPES_DEG.index(10) * len(HEADINGS_DEG) + at(60)]
    assert row["slope"] == pytest.approx(slope) and row["heading"] == pytest.approx(heading)
    assert row["radius"] == pytest.approx(30.0)
    assert row["torque_inner"] == pytest.approx(turn.sprocket_torque.left, rel=1e-6)
    assert row["torque_outer"] == pytest.approx(turn.sprocket_torque.right, rel=1e-6)
    assert row["normal_inner"] == pytest.approx(turn.normal_load.left, rel=1e-9)
    assert row["A_outer"] == pytest.approx(turn.instant_centre_offset.right, rel=1e-6)
    assert row["d"] == pytest.approx(turn.turn_centre_offset, rel=1e-6)


def test_a_right_turn_is_the_mirror_image_of_a_left_turn():
    """Mirrored, a left turn at heading +theta is a right turn at −theta: the inner track is then
    the right one, and every inner/outer quantity and d must come out the same."""
    common = dict(speed=3.0, slopes=[math.radians(10)])
    left = figure6.sweep_heading(
        PAPER_VEHICLE, PAPER_SOIL, curvature=1 / 30, headings=[math.radians(60)], **common
    )[0]
    right = figure6.sweep_heading(
        PAPER_VEHICLE, PAPER_SOIL, curvature=-1 / 30, headings=[math.radians(-60)], **common
    )[0]
    for column in figure6.RESULT_COLUMNS:
        expected = -left[column] if column == "side_slip" else left[column]
        assert right[column] == pytest.approx(expected, rel=1e-6, abs=1e-9), column


def test_points_without_a_steady_state_are_gaps_with_a_reason(heading_rows):
    failed = [row for row in heading_rows if not row["converged"]]
    # gamma = 20° across the slope: the turning centre leaves the contact patch (Fig. 6A gap).
    assert {round(math.degrees(row["slope"])) for row in failed} == {20}
    for row in failed:
        assert row["reason"]
        assert all(math.isnan(row[column]) for column in figure6.RESULT_COLUMNS)
    for row in heading_rows:
        if row["converged"]:
            assert row["reason"] == ""
            assert all(math.isfinite(row[column]) for column in figure6.RESULT_COLUMNS)


def test_progress_is_called_once_per_point():
    calls = []
    rows = figure6.sweep_speed(
        PAPER_VEHICLE,
        PAPER_SOIL,
        slope=0.0,
        heading=0.0,
        radii=[30.0, 100.0],
        speeds=[2.0, 4.0, 6.0],
        progress=lambda: calls.append(1),
    )
    assert len(rows) == len(calls) == 6
    assert [row["radius"] for row in rows] == [30.0] * 3 + [100.0] * 3


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(speed=3.0, curvature=1 / 30, slopes=[], headings=[0.0]), "slopes"),
        (dict(speed=3.0, curvature=0.0, slopes=[0.0], headings=[0.0]), "curvature"),
        (dict(speed=3.0, curvature=1 / 30, slopes=[1.2], headings=[0.0]), "slope"),
    ],
)
def test_sweep_heading_rejects_bad_input(kwargs, message):
    with pytest.raises(ValueError, match=message):
        figure6.sweep_heading(PAPER_VEHICLE, PAPER_SOIL, **kwargs)


@pytest.mark.parametrize("radii", [[30.0, -20.0], [0.0], [math.inf]])
def test_sweep_speed_rejects_bad_radii(radii):
    with pytest.raises(ValueError, match="radii"):
        figure6.sweep_speed(
            PAPER_VEHICLE, PAPER_SOIL, slope=0.0, heading=0.0, radii=radii, speeds=[3.0]
        )


def test_panels_cover_a_to_n_with_columns_the_rows_have():
    assert list(figure6.PANELS) == list("ABCDEFGHIJKLMN")
    for panel in figure6.PANELS.values():
        assert panel.sweep in figure6.SWEEPS
        assert panel.column in figure6.RESULT_COLUMNS
        assert "(" in panel.ylabel  # a unit
    drive_wheel = [letter for letter, p in figure6.PANELS.items() if p.column.startswith("torque")]
    assert drive_wheel == list("KLMN")
    assert all(figure6.PANELS[letter].secondary for letter in drive_wheel)


# --- §3.1 kinematics over inclination and heading (Fig. 6A–E) -----------------------------------


def test_fig6a_uphill_turning_centre_moves_rearward_as_the_slope_steepens(heading_rows):
    """Paper §3.1: at theta = 0, d shifts towards the rear as gamma grows. Agree for 0–15°:
    d = +0.23, +0.11, 0.00, −0.08 m. At 20° (not asserted) it comes back to +0.01 m: the outer
    track then spins (slip 0.62; tan 20° = 0.36 is close to the peak friction E1 = 0.44)."""
    d_uphill = by_slope(heading_rows, "d")[:, at(0)]
    assert decreasing(d_uphill[:4])
    assert d_uphill[0] - d_uphill[3] > 0.25


def test_fig6a_turning_centre_against_heading(heading_rows):
    """Paper §3.1: as theta grows, d shifts forward. Ours, for gamma > 0: d first moves REARWARD,
    to its minimum near theta = 75–90° (gamma = 10°: 0.00 → −1.11 m), then forward to theta =
    180° (+0.49 m). Reason: for 0 < theta < 180° the weight's lateral component
    m·g·sin(gamma)·sin(theta) points into the turn (the inner track is downhill) and exceeds the
    centrifugal force (64.7 kN·sin(theta) vs 11.4 kN at 10°), so the ground must push the hull
    outward, which puts more of the contact ahead of the turning centre (d < 0). The paper's
    forward shift is the longitudinal load transfer (y0 ∝ cos theta, Eq. 22) alone, which in
    ours wins only beyond theta ≈ 90°."""
    d = by_slope(heading_rows, "d")
    for i in (1, 2, 3):  # gamma = 5, 10, 15°
        lowest = HEADINGS_DEG[int(np.nanargmin(d[i]))]
        assert 60 <= lowest <= 90
        assert d[i, at(90)] < d[i, at(0)] - 0.4 * i
        assert increasing(d[i, at(90) :])
        assert d[i, at(180)] > d[i, at(0)]
    # gamma = 0: heading on level ground means nothing
    assert np.ptp(d[0]) < 1e-9


def test_fig6b_inner_ic_offset_grows_with_heading_and_downhill_with_slope(heading_rows):
    """Paper §3.1: the inner IC offset grows nonlinearly with theta and gamma. Agree with theta
    (gamma = 10°: −0.05 → 2.54 m over 0–180°). With gamma only facing downhill (theta = 180°:
    1.00, 1.64, 2.54, 4.33 m for 0–15°); facing uphill it falls (1.00, 0.46, −0.05, −0.68 m)
    because the inner track must then drive to climb, which pulls its IC inboard (A < 0)."""
    a_inner = by_slope(heading_rows, "A_inner")
    for i in (1, 2, 3, 4):
        assert increasing(a_inner[i])
    assert increasing(a_inner[:4, at(180)])
    assert decreasing(a_inner[:4, at(0)])


def test_fig6c_outer_ic_offset_peaks_facing_uphill_not_at_90_degrees(heading_rows):
    """Paper §3.1: for gamma = 0 theta has no effect on the outer IC offset (agree, exactly);
    for gamma > 0 it follows a bell curve with its maximum at theta = 90°. Ours DISAGREES: the
    maximum is facing uphill (theta ≤ 15°) and it falls monotonically to theta = 180° (gamma =
    10°: 3.00 m → 1.17 m at 90° → −0.04 m). The outer track carries the climbing thrust, and
    thrust is slip: uphill it slips most (A large), downhill it brakes (A < 0). At theta = 90°
    there is no climbing and A stays close to its level-ground value (1.11 m)."""
    a_outer = by_slope(heading_rows, "A_outer")
    assert np.ptp(a_outer[0]) < 1e-9
    for i in (1, 2, 3):
        assert HEADINGS_DEG[int(np.nanargmax(a_outer[i]))] <= 15
        assert decreasing(a_outer[i, at(15) :])
        assert a_outer[i, at(90)] == pytest.approx(a_outer[0, at(90)], abs=0.1)
        assert a_outer[i, at(0)] > a_outer[i, at(90)] + 0.5


def test_fig6d_e_slip_ratios_follow_the_ic_offsets(heading_rows):
    """Paper §3.1 (Eqs. 16, 17): slip follows the IC offset. Agree: over the heading sweep the
    outer slip rises with A_outer, the inner slip falls as A_inner grows (a braked inner track,
    IC outboard, skids: delta < 0)."""
    for side, sign in (("outer", 1), ("inner", -1)):
        a = by_slope(heading_rows, f"A_{side}")[1:4].ravel()
        slip = by_slope(heading_rows, f"slip_{side}")[1:4].ravel()
        order = np.argsort(a)
        assert increasing(sign * slip[order])


# --- §3.2 kinematics over radius and speed (Fig. 6F–J) ------------------------------------------


def test_fig6f_turning_centre_moves_forward_with_speed(speed_rows):
    """Paper §3.2: at every radius d moves forward as speed grows. Agree (R = 30 m: −0.47 m at
    1 m/s → +1.99 m at 9 m/s): the centrifugal force needs more contact behind the turning
    centre."""
    d = by_radius(speed_rows, "d")
    for i in range(len(RADII)):
        assert increasing(d[i])
        assert np.nanmax(d[i]) - d[i, 0] > 1.0


def test_fig6g_h_ic_offsets_insensitive_to_speed_at_large_radius(speed_rows):
    """Paper §3.2: at a large radius the IC offsets do not depend on speed. Agree: over 1–9 m/s
    they vary by 0.04 m (inner) and 0.01 m (outer) at R = 200 m against 0.6 m at R = 20 m (1–8
    m/s; 9 m/s slides)."""
    for side in ("inner", "outer"):
        a = by_radius(speed_rows, f"A_{side}")
        spread_large, spread_small = np.ptp(a[-1]), np.nanmax(a[0]) - np.nanmin(a[0])
        assert spread_large < 0.05
        assert spread_small > 10 * spread_large


def test_fig6g_h_ic_offsets_grow_with_radius_on_the_slope(speed_rows):
    """Paper §3.2: |A| of both tracks is negatively correlated with the radius. Ours DISAGREES:
    on the 10° slope both |A| grow with R (v = 3 m/s, R 20 → 200 m: inner 0.07 → 3.89 m,
    outer 2.87 → 7.06 m). A = slip speed / yaw rate, and facing nearly uphill both tracks keep
    a climbing slip of ~2.5 % however large R is, so A ~ slip·R → ∞ in straight driving. (On
    level ground, where the straight-line slip vanishes, A stays at 0.9–1.5 m, R 20–1000 m.)"""
    three = SPEEDS.index(3.0)
    assert increasing(np.abs(by_radius(speed_rows, "A_outer")[:, three]))
    assert increasing(np.abs(by_radius(speed_rows, "A_inner")[1:, three]))
    assert abs(by_radius(speed_rows, "A_inner")[-1, three]) > 3.0


def test_fig6i_j_tighter_turns_brake_the_inner_track_harder(speed_rows):
    """Paper §3.2: the inner track's slip grows as the radius shrinks. Ours: the inner slip
    falls from +0.019 (R = 200 m, the inner track helps to climb) to −0.004 (R = 20 m, braked),
    at 3 m/s. So its skid grows as R shrinks — agreement if the paper counts the inner track's
    skid as positive (the text gives no sign; our copy has no figure images), while |slip| is not
    monotonic on this slope. The outer slip grows as R shrinks (0.034 → 0.116): agree."""
    slip_inner = by_radius(speed_rows, "slip_inner")
    slip_outer = by_radius(speed_rows, "slip_outer")
    for j in range(SPEEDS.index(5.0) + 1):
        assert increasing(slip_inner[:, j])
        assert decreasing(slip_outer[:, j])
    assert slip_inner[0, SPEEDS.index(3.0)] < 0 < slip_inner[-1, SPEEDS.index(3.0)]


def test_fig6i_j_speed_matters_for_slip_only_in_tight_turns(speed_rows):
    """Paper §3.2: speed affects the slip ratios only at small radii. Agree: over 1–9 m/s the
    inner slip varies by < 0.001 at R = 200 m against 0.03 at R = 20 m (1–8 m/s)."""
    for side in ("inner", "outer"):
        slip = by_radius(speed_rows, f"slip_{side}")
        spread_large, spread_small = np.ptp(slip[-1]), np.nanmax(slip[0]) - np.nanmin(slip[0])
        assert spread_large < 1e-3
        assert spread_small > 10 * spread_large


# --- §3.3 dynamics over inclination and heading (Fig. 6K, L) ------------------------------------


def test_fig6k_l_normal_load_shifts_to_the_inner_track(heading_rows):
    """Paper §3.3: the inner drive wheel's load grows with gamma and theta, the outer one's
    falls, because the CG shifts towards the inner track. Agree for the track normal loads
    (Eq. 19) on 0 ≤ theta ≤ 90°: gamma = 10°, inner 179.5 → 202.6 kN, outer 187.6 → 164.5 kN.
    With gamma, the inner load grows only where the heading turns the inner track downhill
    (theta ≥ 30°); facing uphill it falls with cos(gamma) (182.3 → 175.9 kN for 0–15°)."""
    inner, outer = by_slope(heading_rows, "normal_inner"), by_slope(heading_rows, "normal_outer")
    quarter = slice(at(0), at(90) + 1)
    for i in (1, 2, 3):
        assert increasing(inner[i, quarter])
        assert decreasing(outer[i, quarter])
    for theta in (30, 45, 60, 75, 90):
        assert increasing(inner[:, at(theta)])
    for theta in (0, 15, 30, 45, 60, 75, 90):
        assert decreasing(outer[:, at(theta)])
    assert decreasing(inner[:4, at(0)])


def test_fig6k_l_sprocket_torques_fall_from_uphill_to_downhill(heading_rows):
    """Paper §3.3 read for the sprocket torque (the bench's load): the inner load rises with
    theta, the outer falls. Ours: both torques fall from theta = 0 (climbing) to 180°
    (descending); the inner sprocket brakes ever harder (gamma = 10°: +0.5 → −8.6 → −17.8 kN·m
    at 0/90/180°) while the outer one's drive falls (18.2 → 8.7 → −0.4 kN·m). As braking load
    on the inner and driving load on the outer this agrees; in gamma the torques follow the
    heading (uphill both rise, downhill both fall), not the inner/outer split."""
    inner, outer = by_slope(heading_rows, "torque_inner"), by_slope(heading_rows, "torque_outer")
    for i in (1, 2, 3):
        for torque in (inner[i], outer[i]):
            assert torque[at(0)] > torque[at(90)] + 3e3 > torque[at(180)] + 6e3
    assert increasing(outer[:, at(0)]) and increasing(inner[:, at(0)])
    assert decreasing(outer[:4, at(180)]) and decreasing(inner[:4, at(180)])


# --- §3.4 dynamics over radius and speed (Fig. 6M, N) -------------------------------------------


def test_fig6m_n_sprocket_torque_against_radius(speed_rows):
    """Paper §3.4: a larger radius gives a smaller |load| on both sides. Ours agrees for the
    outer sprocket (v = 3 m/s: 19.5 → 11.1 kN·m for R 20 → 200 m) and for the steering share
    (T_outer − T_inner)/2 (10.3 → 1.8 kN·m), but DISAGREES for the inner sprocket: −1.0 →
    +7.4 kN·m. On the 10° slope, facing nearly uphill, both sprockets tend to the straight
    climbing torque (~9.2 kN·m each) as R → ∞; a tight turn adds a braking steering torque
    on the inner side that cancels the climbing one. On level ground (see below) the paper's
    statement holds for both sides."""
    inner, outer = by_radius(speed_rows, "torque_inner"), by_radius(speed_rows, "torque_outer")
    for j in range(SPEEDS.index(5.0) + 1):
        assert decreasing(outer[:, j])
        assert decreasing((outer[:, j] - inner[:, j]) / 2)
        assert increasing(inner[:, j])
    level = figure6.sweep_speed(
        PAPER_VEHICLE, PAPER_SOIL, slope=0.0, heading=0.0, radii=[20.0, 50.0, 200.0], speeds=[3.0]
    )
    assert decreasing(np.array([abs(row["torque_inner"]) for row in level]))
    assert decreasing(np.array([abs(row["torque_outer"]) for row in level]))


def test_fig6m_n_speed_matters_less_for_the_load_at_large_radius(speed_rows):
    """Paper §3.4: speed's effect on the load fades as the radius grows. Agree: over 1–9 m/s
    the torques vary by 0.24/0.36 kN·m (inner/outer) at R = 200 m against 5.3/1.4 kN·m at
    R = 20 m. The paper's 'parabolic decrease with speed' holds in ours for the inner track's
    normal load (−Δ ∝ v², Eq. 19: 186.9 → 144.4 kN at R = 20 m); the torques are not
    parabolic: at R ≤ 50 m the inner torque dips then rises, the outer peaks mid-speed."""
    for side in ("inner", "outer"):
        torque = by_radius(speed_rows, f"torque_{side}")
        spread = np.nanmax(torque, axis=1) - np.nanmin(torque, axis=1)
        assert spread[-1] < 500.0
        assert spread[0] > 2.5 * spread[-1]
        assert decreasing(spread[1:])
    normal = by_radius(speed_rows, "normal_inner")
    fit = np.polyfit(np.square(SPEEDS[:8]), normal[0, :8], 1)
    assert fit[0] < 0
    assert np.allclose(np.polyval(fit, np.square(SPEEDS[:8])), normal[0, :8], rtol=2e-3)


# --- the figure writer -------------------------------------------------------------------------


def test_write_fig6_writes_two_csvs_and_fourteen_pngs(tmp_path):
    paths = write_fig6(
        tmp_path / "fig6",
        progress=False,
        slopes=[0.0, math.radians(10)],
        headings=[0.0, math.radians(90), math.radians(180)],
        radii=[30.0, 200.0],
        speeds=[2.0, 5.0],
    )
    names = sorted(path.name for path in paths)
    assert names == sorted(
        ["fig6_heading.csv", "fig6_speed.csv"] + [f"fig6_{c}.png" for c in "ABCDEFGHIJKLMN"]
    )
    for path in paths:
        assert path.parent == tmp_path / "fig6" and path.exists()
        if path.suffix == ".png":
            assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            assert path.stat().st_size > 15_000
    with (tmp_path / "fig6" / "fig6_heading.csv").open(newline="") as file:
        rows = list(csv.DictReader(file))
    assert len(rows) == 6
    angles = ("slope", "heading", "side_slip")
    header = [f"{name}_deg" if name in angles else name for name in figure6.COLUMNS]
    assert list(rows[0]) == header
    assert [float(row["heading_deg"]) for row in rows[:3]] == [0.0, 90.0, 180.0]
    with (tmp_path / "fig6" / "fig6_speed.csv").open(newline="") as file:
        rows = list(csv.DictReader(file))
    grid = [(float(row["radius"]), float(row["speed"])) for row in rows]
    assert grid == [(30.0, 2.0), (30.0, 5.0), (200.0, 2.0), (200.0, 5.0)]
    assert all(row["converged"] == "True" for row in rows)
    assert float(rows[0]["torque_outer"]) > float(rows[2]["torque_outer"])  # tighter, harder
