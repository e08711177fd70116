"""Test reports a test engineer can file and sign: one run (``RunReport``), or a campaign.

A run report, in this order: the verdict (the word, in a box: readable in black and white), the
measurement table with limits and outcomes, Table 1, the plots (speeds, torques, sync error,
road load, J_equ and, when the run had a chamber, its temperature
and humidity), the events, the run record, operator notes and a sign-off block.

HTML is one self-contained page (plots inline as base64 PNG, no outside requests); the PDF is
made by reportlab (no browser). Plots use line styles as well as colours, so they survive a
black-and-white printer.
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from app.run_record import as_text

MAX_PLOT_POINTS = 4000
STYLES = ("-", "--", ":", "-.")
VERDICT_COLOURS = {"pass": "#1a7f37", "fail": "#cf222e", "not judged": "#6e7781"}

# each plot: title, y label, curves (channel, label)
PLOTS = (
    ("Sprocket speeds", "rad/s", (("target_speed_l", "left target ω*"), ("speed_l", "left"),
                                  ("target_speed_r", "right target ω*"), ("speed_r", "right"))),
    ("Torques", "N·m", (("road_load_l", "left road load T_l"), ("torque_l", "left T_e"),
                        ("road_load_r", "right road load T_l"), ("torque_r", "right T_e"))),
    ("Sync error", "rad/s", (("sync_error", "sync error"), ("correction", "CCC correction"))),
    ("Road load", "N·m", (("road_load_l", "left T_l"), ("road_load_r", "right T_l"))),
    ("Equivalent inertia J_equ", "kg·m²", (("inertia_l", "left"), ("inertia_r", "right"))),
)
# only when the run had a chamber (its channels are NaN without one)
CHAMBER_PLOT = ("Chamber temperature and humidity", "°C, % RH",
                (("chamber_temperature_setpoint", "temperature set-point"),
                 ("chamber_temperature", "air temperature (°C)"),
                 ("chamber_humidity_setpoint", "humidity set-point"),
                 ("chamber_humidity", "relative humidity (%)")))
CHAMBER_CHANNELS = ("chamber_temperature", "chamber_humidity")


@dataclass
class RunReport:
    title: str
    verdict: str | None
    state: str
    measurements: list[dict[str, Any]]
    table1: list[dict[str, Any]] = field(default_factory=list)
    trace: dict[str, np.ndarray] | None = None
    events: list[dict[str, Any]] = field(default_factory=list)  # {"time", "kind", "message"}
    record: dict[str, Any] | None = None
    notes: list[dict[str, Any]] = field(default_factory=list)  # {"user", "time", "text"}
    message: str = ""
    stable_phase: tuple[float, float] | None = None


def _number(value: Any, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value:.{digits}g}" if isinstance(value, float) else str(value)


def limit_text(m: dict[str, Any]) -> str:
    low, high, unit = m.get("low"), m.get("high"), m.get("unit", "")
    if low is not None and high is not None:
        return f"{low:g} to {high:g} {unit}"
    if high is not None:
        return f"<= {high:g} {unit}"
    if low is not None:
        return f">= {low:g} {unit}"
    return "-"


def measurement_rows(measurements: Sequence[dict[str, Any]]) -> list[list[str]]:
    """Name, value, unit, limits, outcome (with the reason when not judged)."""
    rows = []
    for m in measurements:
        outcome = m["outcome"] + (f" ({m['reason']})" if m.get("reason") else "")
        rows.append([m["name"], _number(m["value"]), m["unit"], limit_text(m), outcome])
    return rows


def table1_rows(table1: Sequence[dict[str, Any]]) -> list[list[str]]:
    return [[f"{r['quantity']} {r['side']}", _number(r["theoretical"], 5),
             _number(r["measured"], 5), r["unit"], _number(r["error_pct"], 3)] for r in table1]


def plot_png(trace: dict[str, np.ndarray], title: str, ylabel: str,
             curves: Sequence[tuple[str, str]]) -> bytes:
    t = trace["time"]
    step = max(1, t.size // MAX_PLOT_POINTS)
    figure = Figure(figsize=(7.5, 2.8), dpi=110, layout="constrained")
    axes = figure.add_subplot()
    for i, (channel, label) in enumerate(curves):
        if channel in trace:
            axes.plot(t[::step], trace[channel][::step], STYLES[i % len(STYLES)],
                      label=label, linewidth=0.9)
    axes.set_title(title, fontsize=10)
    axes.set_xlabel("time (s)")
    axes.set_ylabel(ylabel)
    axes.grid(True, alpha=0.3)
    axes.legend(fontsize=7, loc="best")
    buffer = io.BytesIO()
    FigureCanvasAgg(figure).print_png(buffer)
    return buffer.getvalue()


def plots(trace: dict[str, np.ndarray] | None) -> list[tuple[str, bytes]]:
    if trace is None or not trace["time"].size:
        return []
    chosen = PLOTS + ((CHAMBER_PLOT,) if has_chamber(trace) else ())
    return [(title, plot_png(trace, title, ylabel, curves)) for title, ylabel, curves in chosen]


def has_chamber(trace: dict[str, np.ndarray] | None) -> bool:
    """Whether the trace holds chamber readings (all NaN: the bench had no chamber)."""
    return trace is not None and any(
        channel in trace and bool(np.isfinite(trace[channel]).any())
        for channel in CHAMBER_CHANNELS)


def _span(values: np.ndarray, unit: str) -> str:
    finite = values[np.isfinite(values)]
    if not finite.size:
        return "-"
    low, high = float(finite.min()), float(finite.max())
    return f"{low:.1f} {unit}" if round(low, 1) == round(high, 1) else \
        f"{low:.1f} to {high:.1f} {unit}"


def chamber_line(trace: dict[str, np.ndarray] | None, record: dict[str, Any] | None) -> str:
    """One sentence on the run's chamber: the ranges of temperature, humidity and set-points,
    and which chamber (empty: the run had none)."""
    if not has_chamber(trace):
        return ""
    assert trace is not None
    parts = [f"air {_span(trace['chamber_temperature'], '°C')} (set-point "
             f"{_span(trace['chamber_temperature_setpoint'], '°C')})",
             f"humidity {_span(trace['chamber_humidity'], '% RH')} (set-point "
             f"{_span(trace['chamber_humidity_setpoint'], '% RH')})"]
    chamber = (record or {}).get("chamber") or {}
    if chamber:
        where = "emulated" if chamber.get("emulated") else \
            f"{chamber.get('host')}:{chamber.get('port')} unit {chamber.get('unit')}"
        parts.append(f"{where}, map {chamber.get('map')}")
    return "Chamber: " + "; ".join(parts) + "."


def record_rows(record: dict[str, Any] | None) -> list[list[str]]:
    if not record:
        return []
    return [line.split(": ", 1) for line in as_text(record).splitlines()]


SIGN_OFF = ("Tested by", "Reviewed by", "Approved by")


# --- HTML --------------------------------------------------------------------------------------

CSS = """
body { font-family: sans-serif; margin: 2em; color: #111; max-width: 60em; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }
th, td { border: 1px solid #888; padding: 0.2em 0.6em; text-align: left; }
.verdict { font-size: 2.4em; font-weight: bold; padding: 0.3em 0.6em; border: 4px solid;
           display: inline-block; }
.fail td { font-weight: bold; }
.sign td { height: 2.5em; min-width: 12em; }
img { max-width: 100%; }
"""


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], classes: Sequence[str] = ()
           ) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = []
    for i, row in enumerate(rows):
        cls = f' class="{classes[i]}"' if i < len(classes) and classes[i] else ""
        body.append(f"<tr{cls}>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row)
                    + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def verdict_html(verdict: str | None) -> str:
    word = verdict or "not judged"
    colour = VERDICT_COLOURS.get(word, "#6e7781")
    return (f'<div class="verdict" style="color:{colour}">Verdict: '
            f"{html.escape(word.upper())}</div>")


def run_html(report: RunReport) -> str:
    """The run report as one self-contained HTML page."""
    parts = [f"<h1>{html.escape(report.title)}</h1>", verdict_html(report.verdict),
             f"<p>Run ended: <b>{html.escape(report.state)}</b>"
             + (f" ({html.escape(report.message)})" if report.message else "") + "</p>"]
    failed = [m for m in report.measurements if m["outcome"] == "fail"]
    if failed:
        parts.append("<p>Failed: " + "; ".join(
            html.escape(f"{m['name']} = {_number(m['value'])} {m['unit']}, limit "
                        f"{limit_text(m)}") for m in failed) + "</p>")
    parts.append("<h2>Measurements</h2>")
    parts.append(_table(["measurement", "value", "unit", "limits", "outcome"],
                        measurement_rows(report.measurements),
                        ["fail" if m["outcome"] == "fail" else "" for m in report.measurements]))
    if report.table1:
        window = report.stable_phase
        span = f" (stable phase {window[0]:g}-{window[1]:g} s)" if window else ""
        parts.append(f"<h2>Table 1{span}</h2>")
        parts.append(_table(["", "theoretical", "measured", "unit", "error %"],
                            table1_rows(report.table1)))
    images = plots(report.trace)
    if images:
        parts.append("<h2>Plots</h2>")
        for title, png in images:
            data = base64.b64encode(png).decode()
            parts.append(f'<p><img alt="{html.escape(title)}" src="data:image/png;base64,'
                         f'{data}"></p>')
    parts.append("<h2>Events</h2>")
    parts.append(_table(["time", "kind", "message"],
                        [[str(e["time"]), e["kind"], e["message"]] for e in report.events]))
    parts.append("<h2>Run record</h2>")
    line = chamber_line(report.trace, report.record)
    if line:
        parts.append(f"<p>{html.escape(line)}</p>")
    parts.append(_table(["field", "value"], record_rows(report.record)))
    parts.append("<h2>Operator notes</h2>")
    parts.append(_table(["who", "when", "note"],
                        [[n.get("user", ""), n.get("time", ""), n.get("text", "")]
                         for n in report.notes]) if report.notes else "<p>None.</p>")
    parts.append("<h2>Sign-off</h2>")
    parts.append('<table class="sign"><tr><th></th><th>name</th><th>signature</th>'
                 "<th>date</th></tr>" + "".join(
                     f"<tr><td>{role}</td><td></td><td></td><td></td></tr>" for role in SIGN_OFF)
                 + "</table>")
    return _page(report.title, "\n".join(parts))


def _page(title: str, body: str) -> str:
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f"<title>{html.escape(title)}</title><style>{CSS}</style></head>"
            f"<body>\n{body}\n</body></html>\n")


# --- PDF ---------------------------------------------------------------------------------------


def _pdf_text(text: str) -> str:
    """Text for reportlab's standard fonts (WinAnsi): Greek letters spelled out."""
    for greek, latin in (("ω", "omega"), ("τ", "tau"), ("μ", "mu"), ("Δ", "delta"),
                         ("→", "->"), ("…", "...")):
        text = text.replace(greek, latin)
    return text.encode("cp1252", "replace").decode("cp1252")


def _pdf_table(rows: list[list[str]], widths: Sequence[float] | None = None,
               bold_rows: Sequence[int] = ()) -> Any:
    from reportlab.lib import colors
    from reportlab.platypus import Table, TableStyle

    table = Table([[_pdf_text(str(c)) for c in row] for row in rows], colWidths=widths,
                  repeatRows=1)
    style = [("GRID", (0, 0), (-1, -1), 0.5, colors.black),
             ("FONTNAME", (0, 0), (-1, 0), "Helvetica-Bold"),
             ("FONTSIZE", (0, 0), (-1, -1), 8),
             ("BACKGROUND", (0, 0), (-1, 0), colors.lightgrey)]
    style += [("FONTNAME", (0, r), (-1, r), "Helvetica-Bold") for r in bold_rows]
    table.setStyle(TableStyle(style))
    return table


def run_pdf(report: RunReport) -> bytes:
    """The run report as a PDF (A4)."""
    from reportlab.lib.pagesizes import A4
    from reportlab.lib.styles import getSampleStyleSheet
    from reportlab.lib.units import cm
    from reportlab.platypus import Image, Paragraph, SimpleDocTemplate, Spacer, TableStyle

    styles = getSampleStyleSheet()
    h2, story = styles["Heading2"], []
    word = (report.verdict or "not judged").upper()
    story.append(Paragraph(_pdf_text(html.escape(report.title)), styles["Title"]))
    verdict = _pdf_table([[f"VERDICT: {word}"]], [17 * cm])
    verdict.setStyle(TableStyle([("BOX", (0, 0), (-1, -1), 3, "black"),
                                 ("FONTNAME", (0, 0), (-1, -1), "Helvetica-Bold"),
                                 ("FONTSIZE", (0, 0), (-1, -1), 22),
                                 ("TOPPADDING", (0, 0), (-1, -1), 10),
                                 ("BOTTOMPADDING", (0, 0), (-1, -1), 12),
                                 ("BACKGROUND", (0, 0), (-1, -1), "white")]))
    story += [verdict, Spacer(1, 6)]
    ended = f"Run ended: {report.state}" + (f" ({report.message})" if report.message else "")
    story.append(Paragraph(_pdf_text(html.escape(ended)), styles["Normal"]))
    story.append(Paragraph("Measurements", h2))
    rows = measurement_rows(report.measurements)
    bold = [i + 1 for i, m in enumerate(report.measurements) if m["outcome"] == "fail"]
    story.append(_pdf_table([["measurement", "value", "unit", "limits", "outcome"], *rows],
                            [5 * cm, 2 * cm, 1.5 * cm, 2.5 * cm, 6 * cm], bold))
    if report.table1:
        story.append(Paragraph("Table 1", h2))
        story.append(_pdf_table([["", "theoretical", "measured", "unit", "error %"],
                                 *table1_rows(report.table1)]))
    images = plots(report.trace)
    if images:
        story.append(Paragraph("Plots", h2))
        for _, png in images:
            story.append(Image(io.BytesIO(png), width=17 * cm, height=17 * cm * 2.8 / 7.5))
    story.append(Paragraph("Events", h2))
    story.append(_pdf_table([["time", "kind", "message"],
                             *[[str(e["time"]), e["kind"], e["message"][:90]]
                               for e in report.events]]))
    story.append(Paragraph("Run record", h2))
    line = chamber_line(report.trace, report.record)
    if line:
        story.append(Paragraph(_pdf_text(html.escape(line)), styles["Normal"]))
    story.append(_pdf_table([["field", "value"],
                             *[[k, v[:80]] for k, v in record_rows(report.record)]]))
    story.append(Paragraph("Operator notes", h2))
    if report.notes:
        story.append(_pdf_table([["who", "when", "note"], *[
            [n.get("user", ""), n.get("time", "")[:19], n.get("text", "")[:80]]
            for n in report.notes]]))
    else:
        story.append(Paragraph("None.", styles["Normal"]))
    story.append(Paragraph("Sign-off", h2))
    sign = _pdf_table([["", "name", "signature", "date"], *[[r, "", "", ""] for r in SIGN_OFF]],
                      [3 * cm, 5 * cm, 5 * cm, 3 * cm])
    sign.setStyle(TableStyle([("ROWBACKGROUNDS", (0, 1), (-1, -1), ["white"]),
                              ("TOPPADDING", (0, 1), (-1, -1), 14)]))
    story.append(sign)
    buffer = io.BytesIO()
    SimpleDocTemplate(buffer, pagesize=A4, title=_pdf_text(report.title),
                      leftMargin=2 * cm, rightMargin=2 * cm).build(story)
    return buffer.getvalue()


# --- campaign reports ----------------------------------------------------------------------------


@dataclass
class CampaignReport:
    title: str
    parameters: list[str]  # the swept paths
    runs: list[dict[str, Any]]  # {"id", "parameters", "state", "verdict", "measurements"}


def measurement_names(runs: Sequence[dict[str, Any]]) -> list[str]:
    names: list[str] = []
    for run in runs:
        for m in run.get("measurements") or []:
            if m["name"] not in names:
                names.append(m["name"])
    return names


def campaign_rows(report: CampaignReport) -> tuple[list[str], list[list[str]]]:
    """Header and one row per run: id, swept parameters, state, verdict, each measurement."""
    names = measurement_names(report.runs)
    header = ["run", *report.parameters, "state", "verdict", *names]
    rows = []
    for run in report.runs:
        values = {m["name"]: m for m in run.get("measurements") or []}
        cells = [str(run["id"]), *(str(run["parameters"].get(p, "")) for p in report.parameters),
                 run["state"], run.get("verdict") or "-"]
        for name in names:
            m = values.get(name)
            cells.append("-" if m is None else _number(m["value"]) + (
                " FAIL" if m["outcome"] == "fail" else ""))
        rows.append(cells)
    return header, rows


def _as_number(value: Any) -> float | None:
    if isinstance(value, bool):
        return float(value)
    return float(value) if isinstance(value, (int, float)) else None


def campaign_plots(report: CampaignReport) -> list[tuple[str, bytes]]:
    """Per swept parameter: one panel per measurement, its value against the parameter."""
    names = measurement_names(report.runs)
    out = []
    for parameter in report.parameters:
        xs = [_as_number(run["parameters"].get(parameter)) for run in report.runs]
        if not names or all(x is None for x in xs):
            continue
        columns = 3
        rows = math.ceil(len(names) / columns)
        figure = Figure(figsize=(8.5, 2.2 * rows), dpi=100, layout="constrained")
        for i, name in enumerate(names):
            axes = figure.add_subplot(rows, columns, i + 1)
            points = [(x, m["value"], m) for x, run in zip(xs, report.runs, strict=True)
                      for m in run.get("measurements") or []
                      if m["name"] == name and x is not None and m["value"] is not None]
            for x, y, m in points:  # filled: judged pass, cross: fail, open: not judged
                marker = {"pass": "o", "fail": "x"}.get(m["outcome"], "s")
                axes.plot(x, y, marker, color="black",
                          fillstyle="full" if m["outcome"] == "pass" else "none")
            high = next((m["high"] for _, _, m in points if m["high"] is not None), None)
            if high is not None:
                axes.axhline(high, linestyle="--", color="grey", linewidth=0.8)
            axes.set_title(name, fontsize=7)
            axes.tick_params(labelsize=6)
            axes.set_xlabel(parameter, fontsize=6)
        buffer = io.BytesIO()
        FigureCanvasAgg(figure).print_png(buffer)
        out.append((parameter, buffer.getvalue()))
    return out


def campaign_html(report: CampaignReport) -> str:
    header, rows = campaign_rows(report)
    verdicts = [run.get("verdict") or "not judged" for run in report.runs]
    summary = ", ".join(f"{verdicts.count(v)} {v}" for v in ("pass", "fail", "not judged"))
    parts = [f"<h1>{html.escape(report.title)}</h1>", f"<p>{len(rows)} runs: {summary}</p>",
             "<h2>Measurements by run</h2>", _table(header, rows)]
    for parameter, png in campaign_plots(report):
        parts.append(f"<h2>Against {html.escape(parameter)}</h2>")
        data = base64.b64encode(png).decode()
        parts.append(f'<p><img alt="{html.escape(parameter)}" '
                     f'src="data:image/png;base64,{data}"></p>')
    return _page(report.title, "\n".join(parts))


def campaign_pdf(report: CampaignReport) -> bytes:
    from reportlab.lib.pagesizes import A4, landscape
    from reportlab.lib.styles import getSampleStyleSheet
    from reportlab.lib.units import cm
    from reportlab.platypus import Image, Paragraph, SimpleDocTemplate

    styles = getSampleStyleSheet()
    header, rows = campaign_rows(report)
    story = [Paragraph(_pdf_text(html.escape(report.title)), styles["Title"]),
             Paragraph("Measurements by run", styles["Heading2"]),
             _pdf_table([[h.replace("_", "\n").replace(".", "\n") for h in header], *rows])]
    for parameter, png in campaign_plots(report):
        story.append(Paragraph(_pdf_text(f"Against {parameter}"), styles["Heading2"]))
        rows_of_panels = math.ceil(len(measurement_names(report.runs)) / 3)
        # at most 15 cm: the landscape page's frame is 15.5 cm high (17 cm did not fit)
        story.append(Image(io.BytesIO(png), width=24 * cm,
                           height=min(24 * cm * 2.2 * rows_of_panels / 8.5, 15 * cm)))
    buffer = io.BytesIO()
    SimpleDocTemplate(buffer, pagesize=landscape(A4), title=_pdf_text(report.title),
                      leftMargin=1 * cm, rightMargin=1 * cm).build(story)
    return buffer.getvalue()
