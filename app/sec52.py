"""``trackbench figures sec52``: the §5.2 comparison (paper Figure 12B): target sprocket speeds
with and without load distribution and slip on a 10° circular ramp, beside the paper's numbers,
with plots of J_equ and road load per side over one lap. (The closed-loop cases are in
``app.reproduce``.)"""

from __future__ import annotations

import math
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from core.lap import LapPoint, circular_ramp_lap  # noqa: E402
from core.params import PAPER_SOIL, PAPER_VEHICLE  # noqa: E402

SPEED, RADIUS, SLOPE_DEG = 5.0, 50.0, 10.0  # §5.2
PAPER = {"with": (16.81, 18.24), "without": (16.98, 17.95)}  # rad/s, inner / outer
START, END = "<!-- sec52:start -->", "<!-- sec52:end -->"


def _laps(progress: bool) -> dict[str, list[LapPoint]]:
    cases = {"with": True, "without": False}
    laps = {}
    for name, distribute in tqdm(cases.items(), desc="§5.2 lap", disable=not progress):
        laps[name] = circular_ramp_lap(
            PAPER_VEHICLE,
            PAPER_SOIL,
            speed=SPEED,
            curvature=1 / RADIUS,
            slope=math.radians(SLOPE_DEG),
            load_distribution=distribute,
        )
    return laps


def _column(lap: list[LapPoint], name: str) -> np.ndarray:
    return np.array([getattr(point, name) for point in lap])


def _plot(laps: dict[str, list[LapPoint]], name: str, label: str, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4))
    for case, style in (("with", "-"), ("without", "--")):
        heading = np.degrees([p.heading for p in laps[case]])
        values = _column(laps[case], name)
        ax.plot(heading, values[:, 0], "C0" + style, label=f"inner (left), {case}")
        ax.plot(heading, values[:, 1], "C3" + style, label=f"outer (right), {case}")
    ax.set_xlabel("heading on the ramp θ (°, 0 = facing uphill)")
    ax.set_ylabel(label)
    ax.set_title(
        f"{SLOPE_DEG:.0f}° circular ramp, R = {RADIUS:.0f} m, v = {SPEED:.0f} m/s, one lap"
    )
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _table(laps: dict[str, list[LapPoint]]) -> str:
    rows = [
        "| case | side | paper (rad/s) | ours, lap mean (rad/s) | ours, lap min–max "
        "| ours vs paper |",
        "|---|---|---|---|---|---|",
    ]
    for case in ("with", "without"):
        speeds = _column(laps[case], "target_speed")
        for side, index in (("inner", 0), ("outer", 1)):
            paper, ours = PAPER[case][index], speeds[:, index]
            rows.append(
                f"| {case} load distribution and slip | {side} | {paper:.2f} | {ours.mean():.2f} "
                f"| {ours.min():.2f}–{ours.max():.2f} | {100 * (ours.mean() / paper - 1):+.1f} % |"
            )
    spread = {c: _column(laps[c], "target_speed").mean(0) for c in laps}
    rows.append("")
    rows.append(
        "Deviation with vs without (paper: inner −1.01 %, outer +1.58 %): ours inner "
        f"{100 * (spread['with'][0] / spread['without'][0] - 1):+.2f} %, outer "
        f"{100 * (spread['with'][1] / spread['without'][1] - 1):+.2f} %."
    )
    return "\n".join(rows)


def write_sec52(out_dir: Path, progress: bool = True, doc: Path | None = None) -> list[Path]:
    """Write the §5.2 plots and table into out_dir (and into ``doc`` between its markers)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    laps = _laps(progress)
    paths = [
        _plot(laps, "target_speed", "target sprocket speed (rad/s)", out_dir / "sec52_speed.png"),
        _plot(laps, "inertia", "J_equ per side (kg·m²)", out_dir / "sec52_inertia.png"),
        _plot(laps, "road_load", "road load per side T_l (N·m)", out_dir / "sec52_road_load.png"),
    ]
    table = _table(laps)
    table_path = out_dir / "sec52.md"
    table_path.write_text(table + "\n")
    paths.append(table_path)
    if doc is not None:
        _update_doc(doc, table, paths[:3])
        paths.append(doc)
    return paths


def _update_doc(doc: Path, table: str, figures: list[Path]) -> None:
    """Replace the block between the sec52 markers (created at the end if missing)."""
    links = "\n".join(
        f"![{p.stem}]({Path(p).resolve().relative_to(doc.resolve().parent)})" for p in figures
    )
    block = f"{START}\n{table}\n\n{links}\n{END}"
    text = doc.read_text() if doc.exists() else ""
    if START in text and END in text:
        text = re.sub(re.escape(START) + ".*?" + re.escape(END), lambda _: block, text, flags=re.S)
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    doc.write_text(text)
