"""Writers for the paper's figures: CSV data and one PNG per panel.

Called by ``trackbench figures NAME --out DIR``. The physics is in ``core``; this module only
runs it, converts units for people (degrees, kN) and draws with matplotlib's Agg canvas (no
pyplot, so no global figure state and no display needed).
"""

from __future__ import annotations

import csv
import math
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from tqdm import tqdm

from core import figure6
from core.params import PAPER_SOIL, PAPER_VEHICLE

# Angles go to the CSV and the plots in degrees, under a name that says so.
_ANGLE_COLUMNS = ("slope", "heading", "side_slip")

# How each sweep reads in the plots: (x label, x to display units, legend, curve to display units).
_AXES = {
    "heading": (
        "heading θ on the slope (°, 0 = facing uphill)",
        math.degrees,
        "γ = {:g}°",
        math.degrees,
    ),
    "speed": ("speed v (m/s)", float, "R = {:g} m", float),
}


def write_fig6(
    out_dir: Path,
    progress: bool = True,
    *,
    slopes: Sequence[float] = figure6.SLOPES,
    headings: Sequence[float] = figure6.HEADINGS,
    radii: Sequence[float] = figure6.RADII,
    speeds: Sequence[float] = figure6.SPEEDS,
) -> list[Path]:
    """Figure 6 A–N for the paper's vehicle and soil: two CSVs and 14 PNGs in ``out_dir``.

    Grids in SI (slopes and headings in rad, radii in m, speeds in m/s); the defaults are the
    full grids, coarser ones make a quick look. Returns the written paths.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    total = len(slopes) * len(headings) + len(radii) * len(speeds)
    with tqdm(total=total, desc="fig6", unit="pt", file=sys.stderr, disable=not progress) as bar:
        sweeps = {
            "heading": figure6.sweep_heading(
                PAPER_VEHICLE,
                PAPER_SOIL,
                speed=figure6.HEADING_SWEEP_SPEED,
                curvature=figure6.HEADING_SWEEP_CURVATURE,
                slopes=slopes,
                headings=headings,
                progress=bar.update,
            ),
            "speed": figure6.sweep_speed(
                PAPER_VEHICLE,
                PAPER_SOIL,
                slope=figure6.SPEED_SWEEP_SLOPE,
                heading=figure6.SPEED_SWEEP_HEADING,
                radii=radii,
                speeds=speeds,
                progress=bar.update,
            ),
        }
    paths = [_write_csv(out_dir / f"fig6_{name}.csv", rows) for name, rows in sweeps.items()]
    for letter, panel in figure6.PANELS.items():
        paths.append(_plot_panel(out_dir / f"fig6_{letter}.png", letter, panel, sweeps))
    return paths


def _for_people(row: dict) -> dict:
    """The row with its angles in degrees (``<name>_deg``), rounded off the rad→° noise."""
    return {
        (f"{key}_deg" if key in _ANGLE_COLUMNS else key): (
            round(math.degrees(value), 9) if key in _ANGLE_COLUMNS else value
        )
        for key, value in row.items()
    }


def _write_csv(path: Path, rows: list[dict]) -> Path:
    table = [_for_people(row) for row in rows]
    with path.open("w", newline="", encoding="utf-8") as file:
        writer = csv.DictWriter(file, fieldnames=list(table[0]))
        writer.writeheader()
        writer.writerows(table)
    return path


def _conditions(sweep: str) -> str:
    """The fixed operating point of a sweep, for the plot's subtitle."""
    if sweep == "heading":
        radius = 1.0 / figure6.HEADING_SWEEP_CURVATURE
        return f"v = {figure6.HEADING_SWEEP_SPEED:g} m/s, R = {radius:g} m left turn"
    return (
        f"γ = {math.degrees(figure6.SPEED_SWEEP_SLOPE):g}°, "
        f"θ = {math.degrees(figure6.SPEED_SWEEP_HEADING):g}°, left turns"
    )


def _curves(rows: list[dict], sweep: figure6.Sweep) -> dict[float, list[dict]]:
    """Rows grouped by the curve parameter, in sweep order."""
    curves: dict[float, list[dict]] = {}
    for row in rows:
        curves.setdefault(row[sweep.curve], []).append(row)
    return curves


def _plot_panel(path: Path, letter: str, panel: figure6.Panel, sweeps: dict) -> Path:
    sweep = figure6.SWEEPS[panel.sweep]
    xlabel, to_x, legend, to_curve = _AXES[panel.sweep]
    fig = Figure(figsize=(7.0, 5.6 if panel.secondary else 4.8), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    if panel.secondary:
        main, below = fig.subplots(2, 1, sharex=True, height_ratios=(3, 1.3))
        series = ((main, panel.column, panel.ylabel), (below, *panel.secondary))
    else:
        main = fig.subplots()
        series = ((main, panel.column, panel.ylabel),)
    for value, rows in _curves(sweeps[panel.sweep], sweep).items():
        x = [to_x(row[sweep.x]) for row in rows]
        label = legend.format(round(to_curve(value), 6))
        for ax, column, _ in series:
            y = [row[column] * panel.scale for row in rows]  # NaN (not converged) leaves a gap
            ax.plot(x, y, marker=".", markersize=4, label=label)
    for ax, _, ylabel in series:
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    series[-1][0].set_xlabel(xlabel)
    if panel.sweep == "heading":
        series[-1][0].set_xticks(range(0, 181, 30))
    main.legend(fontsize="small")
    title = "\n".join(textwrap.wrap(f"Figure 6{letter}: {panel.title}", 70))
    main.set_title(f"{title}\n{_conditions(panel.sweep)}", fontsize="medium")
    fig.savefig(path)
    return path
