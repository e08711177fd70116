"""The chamber in the run report (app.report: only when the trace has chamber data) and in the
bench status (the last reading of a run's frames)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from app.report import RunReport, chamber_line, has_chamber, plots, run_html, run_pdf
from core.loop import TRACE_COLUMNS

pytestmark = pytest.mark.unit


def trace(with_chamber: bool) -> dict[str, np.ndarray]:
    t = np.linspace(0.0, 10.0, 101)
    nan = np.full_like(t, np.nan)
    channels = {name: np.ones_like(t) for name in TRACE_COLUMNS} | {"time": t}
    if with_chamber:  # a ramp from -10 °C to -30 °C towards its set-point, humidity held at 40 %
        channels |= {"chamber_temperature": -10.0 - 2.0 * t,
                     "chamber_temperature_setpoint": np.full_like(t, -30.0),
                     "chamber_humidity": np.full_like(t, 40.0),
                     "chamber_humidity_setpoint": np.full_like(t, 40.0),
                     "chamber_state": np.ones_like(t)}
    else:
        channels |= {name: nan for name in ("chamber_temperature", "chamber_humidity",
                                            "chamber_temperature_setpoint",
                                            "chamber_humidity_setpoint", "chamber_state")}
    return channels


RECORD = {"chamber": {"emulated": False, "host": "10.0.0.7", "port": 502, "unit": 1,
                      "map": "lab.yaml", "map_sha256": "ab" * 32}}


def report(with_chamber: bool) -> RunReport:
    return RunReport(title="chamber run", verdict="pass", state="passed", measurements=[],
                     trace=trace(with_chamber), record=RECORD if with_chamber else None)


def test_a_trace_with_chamber_data_gets_the_chamber_plot_and_line() -> None:
    assert has_chamber(trace(True))
    assert [title for title, _ in plots(trace(True))][-1] == "Chamber temperature and humidity"
    line = chamber_line(trace(True), RECORD)
    assert line == ("Chamber: air -30.0 to -10.0 °C (set-point -30.0 °C); humidity 40.0 % RH "
                    "(set-point 40.0 % RH); 10.0.0.7:502 unit 1, map lab.yaml.")
    page = run_html(report(True))
    assert 'alt="Chamber temperature and humidity"' in page and line in page


def test_all_nan_chamber_channels_mean_no_chamber_plot_nor_line() -> None:
    assert not has_chamber(trace(False))
    assert "Chamber temperature and humidity" not in [title for title, _ in plots(trace(False))]
    assert chamber_line(trace(False), None) == ""
    assert "Chamber" not in run_html(report(False))


def test_the_pdf_mentions_the_chamber_only_when_there_was_one() -> None:
    from io import BytesIO

    from pypdf import PdfReader

    def text(with_chamber: bool) -> str:
        pages = PdfReader(BytesIO(run_pdf(report(with_chamber)))).pages
        return re.sub(r"\s+", " ", " ".join(p.extract_text() for p in pages))

    assert "Chamber: air -30.0 to -10.0 °C" in text(True)
    assert "Chamber" not in text(False)


def test_the_bench_status_chamber_is_the_last_reading_of_a_runs_frames() -> None:
    from app.scheduler.recorder import chamber_reading, event_alarms

    rows = np.full((3, len(TRACE_COLUMNS)), np.nan)
    rows[:, 0] = [1.0, 2.0, 3.0]
    assert chamber_reading(7, rows, []) is None  # no chamber: NaN channels
    rows[:, -5:] = [[-29.0, 40.0, -30.0, np.nan, 1.0]] * 2 + [[-29.5, 41.0, -30.0, np.nan, 2.0]]
    assert chamber_reading(7, rows, ["door_open"]) == {
        "run_id": 7, "time": 3.0, "temperature_c": -29.5, "humidity_pct": 41.0,
        "state": "alarm", "alarms": ["door_open"],
        "setpoints": {"temperature_c": -30.0, "humidity_pct": None}}
    assert event_alarms("abort: chamber alarm: door_open, over_temperature (state alarm)") == {
        "alarms": ["door_open", "over_temperature"], "state": "alarm"}
    assert event_alarms("fault: chamber alarm: no alarm bit set (state fault)") == {
        "alarms": [], "state": "fault"}
    assert event_alarms("abort: operator") is None
