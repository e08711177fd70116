"""``trackbench simulate`` and ``trackbench reproduce``: real runs, their files, their reports."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from app.cli import main
from app.simulate import read_parquet
from core.loop import TRACE_COLUMNS
from core.profiles import preset, profile_from_dict

pytestmark = pytest.mark.unit

SHORT = preset("pulse-disturbance").replace(
    name="short-pulse",
    duration=6.0,
    initial_speed=4.0,
    segments=[{"start": 0.0, "end": 6.0, "speed": 4.0}],
    disturbances=[{"type": "torque-pulse", "side": "left", "amplitude": 500.0, "start": 3.0,
                   "duration": 0.5}],
    stable_phase={"start": 1.0, "end": 6.0},
)
METRIC_KEYS = {"sync_deviation_max", "sync_deviation_final", "speed_error_pct",
               "torque_error_pct", "response_time_ms", "simulated_time_s", "wall_time_s",
               "passed"}


@pytest.fixture(scope="module")
def short_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("profiles") / "short.yaml"
    path.write_text(SHORT.to_yaml())
    return path


def simulate(capsys, *args: str) -> tuple[int, dict]:
    code = main(["simulate", *args, "--json", "--no-progress"])
    return code, json.loads(capsys.readouterr().out)


def test_simulate_prints_the_metrics_and_writes_trace_plots_and_profile(
    short_file, tmp_path, capsys
) -> None:
    code, metrics = simulate(capsys, str(short_file), "--out", str(tmp_path))
    assert METRIC_KEYS <= set(metrics)
    assert set(metrics["speed_error_pct"]) == {"left", "right"}
    assert set(metrics["response_time_ms"]) >= {"mean", "max"}
    assert metrics["simulated_time_s"] == pytest.approx(6.0)
    assert code == (0 if metrics["passed"] else 1)
    assert 0.05 < metrics["sync_deviation_max"] < 0.5  # the pulse shows, and CCC holds it

    trace = read_parquet(tmp_path / "trace.parquet")
    assert list(trace) == list(TRACE_COLUMNS) and trace["time"].size == 6000
    csv = np.loadtxt(tmp_path / "trace.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(csv[:, TRACE_COLUMNS.index("speed_l")], trace["speed_l"],
                               rtol=1e-8)
    assert np.abs(trace["sync_error"]).max() == pytest.approx(metrics["sync_deviation_max"])
    for name in ("speeds.png", "torques.png", "sync.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ran = json.loads((tmp_path / "profile.json").read_text())
    assert ran["name"] == "short-pulse" and ran["control"]["cross_coupling"] is True
    kinds = [e["kind"] for e in json.loads((tmp_path / "events.json").read_text())]
    assert kinds == ["start", "end"]


def test_no_ccc_switches_cross_coupling_off_and_the_pulse_grows(
    short_file, tmp_path, capsys
) -> None:
    _, with_ccc = simulate(capsys, str(short_file), "--out", str(tmp_path / "on"))
    _, without = simulate(capsys, str(short_file), "--no-ccc", "--out", str(tmp_path / "off"))
    ran = json.loads((tmp_path / "off" / "profile.json").read_text())
    assert ran["control"]["cross_coupling"] is False
    assert without["sync_deviation_max"] > 2 * with_ccc["sync_deviation_max"]


def write_profile(path: Path, changes) -> Path:
    data = SHORT.to_dict()
    changes(data)
    path.write_text(json.dumps(data))
    return path


def test_an_invalid_profile_lists_every_error_by_path_and_runs_nothing(tmp_path, capsys) -> None:
    def mistakes(data: dict) -> None:
        data["colour"] = "red"
        data["segments"].append({"start": 5.0, "end": 6.0, "speed": 4.0})  # overlaps the first
        data["disturbances"][0]["start"] = 99.0  # after the end of the test
        data["disturbances"].append({"type": "delay", "side": "left", "delay": 5.0,
                                     "start": 1.0})  # longer than the buffer

    out = tmp_path / "out"
    path = write_profile(tmp_path / "bad.json", mistakes)
    assert main(["simulate", str(path), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    for where in ("colour", "segments.1.start", "disturbances.0.start", "disturbances.1.delay"):
        assert re.search(rf"^(error: )?{re.escape(where)}: ", err, re.M), where
    assert not out.exists()

    path = write_profile(tmp_path / "negative.json", lambda d: d.update(duration=-1.0))
    assert main(["simulate", str(path), "--out", str(out), "--no-progress"]) == 2
    assert re.search(r"^error: duration: .*greater than 0", capsys.readouterr().err, re.M)
    assert not out.exists()


def test_an_unknown_preset_or_missing_file_is_a_clear_error(tmp_path, capsys) -> None:
    assert main(["simulate", "no-such-preset", "--out", str(tmp_path)]) == 2
    assert "neither a preset" in capsys.readouterr().err


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("reproduce")
    assert main(["reproduce", "--out", str(out), "--no-progress"]) == 0
    return out, (out / "report.md").read_text()


def _row(text: str, quantity: str) -> float:
    match = re.search(rf"\| {re.escape(quantity)} \| [^|]+ \| (-?[\d.]+) \|", text)
    assert match, quantity
    return float(match.group(1))


def test_reproduce_writes_every_case_with_ours_beside_the_paper(report) -> None:
    out, text = report
    for heading in ("Figure 10A", "Figure 10B", "Figure 12", "Table 1", "Response time"):
        assert f"## {heading}" in text
    for png in ("fig10a", "fig10b", "fig12", "fig14"):
        assert (out / f"{png}.png").read_bytes()[:4] == b"\x89PNG"
        assert f"({png}.png)" in text
    # the paper's claim, measured: cross-coupling makes the sides several times more in sync
    assert _row(text, "sync deviation with CCC (rad/s)") < _row(
        text, "sync deviation without CCC (rad/s)") / 2
    assert _row(text, "max sync deviation with CCC (rad/s)") < _row(
        text, "max sync deviation without CCC (rad/s)") / 3
    assert _row(text, "inner speed fluctuation with CCC (rad/s)") < _row(
        text, "inner speed fluctuation without CCC (rad/s)")
    errors = re.findall(r"\| (?:left|right) (?:speed|torque) \|(?: [^|]+ \|){5} ([\d.]+) \|", text)
    assert len(errors) == 4 and all(float(e) < 2.5 for e in errors)  # Table 1: under 2.5 %


DOC = Path(__file__).resolve().parents[1] / "docs" / "test-runs.md"


def test_the_user_document_lists_every_channel_and_its_example_is_a_valid_profile() -> None:
    text = DOC.read_text()
    for name in TRACE_COLUMNS:
        assert f"`{name}`" in text, name
    example = re.search(r"```yaml\n(.*?)```", text, re.S).group(1)
    profile = profile_from_dict(yaml.safe_load(example))
    assert profile.name == "climb-and-turn" and len(profile.disturbances) == 2


# every preset's verdict, with and without cross-coupling (virtual time, headless): the pulse and
# delay presets carry the paper's sync-deviation claim, so without CCC they fail on it alone
PRESET_VERDICTS = {
    "straight": ("pass", "pass", set()),
    "pulse-disturbance": ("pass", "fail", {"sync_deviation_max"}),
    "delay-disturbance": ("pass", "fail", {"sync_deviation_max", "response_time_max"}),
    "ramp-steering": ("pass", "fail", {"sync_deviation_max"}),
    "load-steering-test": ("pass", "pass", set()),
    "cold-start": ("pass", "pass", set()),  # conditioned in virtual time first
    "load-steering-hot": ("pass", "pass", set()),
}
MARGIN = 0.15  # every judged measurement of a passing preset stays 15 % inside its limit


@pytest.mark.parametrize("name", sorted(PRESET_VERDICTS))
def test_every_preset_passes_its_limits_with_ccc_and_the_disturbed_ones_fail_without(
    name, tmp_path, capsys
) -> None:
    with_ccc, without_ccc, failing = PRESET_VERDICTS[name]
    code, on = simulate(capsys, name, "--out", str(tmp_path / "on"))
    assert (on["verdict"], code) == (with_ccc, 0)
    for m in on["measurements"]:
        if m["outcome"] == "pass":
            assert m["value"] <= (1 - MARGIN) * m["high"], m
    code, off = simulate(capsys, name, "--no-ccc", "--out", str(tmp_path / "off"))
    assert (off["verdict"], code) == (without_ccc, 0 if without_ccc == "pass" else 1)
    assert {m["name"] for m in off["measurements"] if m["outcome"] == "fail"} == failing


def test_simulate_cold_start_soaks_the_emulated_chamber_in_virtual_time(tmp_path, capsys) -> None:
    code, metrics = simulate(capsys, "cold-start", "--out", str(tmp_path))
    assert (code, metrics["verdict"]) == (0, "pass")
    events = json.loads((tmp_path / "events.json").read_text())
    conditioned = next(e for e in events if e["kind"] == "conditioned")
    # 53 K down at 2 K/min (≈ 1600 s to within 2 K) and the 1800 s hold: about an hour of chamber
    # time, which the virtual clock skips
    took = float(re.search(r"after (\d+) s", conditioned["message"]).group(1))
    assert 1500.0 + 1800.0 < took < 1800.0 + 2400.0
    trace = read_parquet(tmp_path / "trace.parquet")
    assert np.all(np.abs(trace["chamber_temperature"] + 30.0) <= 2.0)
    assert np.all(trace["chamber_temperature_setpoint"] == -30.0)
    assert json.loads((tmp_path / "record.json").read_text())["chamber"]["emulated"] is True
    from pypdf import PdfReader

    page = (tmp_path / "report.html").read_text()
    assert 'alt="Chamber temperature and humidity"' in page
    assert page.count("data:image/png;base64,") == 6  # the five plots and the chamber's
    assert re.search(r"Chamber: air -(29|30)\.\d( to -\d+\.\d)? °C \(set-point -30\.0 °C\)", page)
    text = re.sub(r"\s+", " ", " ".join(
        p.extract_text() for p in PdfReader(tmp_path / "report.pdf").pages))
    assert "Chamber: air -" in text and "set-point -30.0" in text and "emulated, map" in text


def test_simulate_writes_a_test_report_whose_pdf_reads_back(short_file, tmp_path, capsys) -> None:
    from pypdf import PdfReader

    code, metrics = simulate(capsys, str(short_file), "--no-ccc", "--out", str(tmp_path))
    assert metrics["verdict"] == "fail" and code == 1  # 0.15 rad/s: the pulse without CCC
    text = " ".join(page.extract_text() for page in PdfReader(tmp_path / "report.pdf").pages)
    text = re.sub(r"\s+", " ", text)
    assert "VERDICT: FAIL" in text
    for m in metrics["measurements"]:
        assert m["name"] in text
    assert "Sign-off" in text and "spec_sha256" in text
    page = (tmp_path / "report.html").read_text()
    assert "Verdict: FAIL" in page and page.count("data:image/png;base64,") == 5
    assert "Chamber" not in page and "Chamber:" not in text  # no chamber: NaN channels, no plot
    assert not re.search(r"(src|href)=\"(https?:)?//", page)  # self-contained
    record = json.loads((tmp_path / "record.json").read_text())
    assert record["clock"] == "virtual" and record["profile"]["name"] == "short-pulse"
