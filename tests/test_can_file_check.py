"""The EDS and DBC checked up front (drivers/can/file_check.py): the CLI, the registry, the API."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from drivers.can import protocol as p
from drivers.can.file_check import (
    SENSOR_FRAMES,
    FileCheckError,
    check_dbc,
    check_eds,
    check_files,
    drive_needs,
)
from drivers.registry import BenchSpec
from tests.can_files import dbc_text, eds_text, with_frame_id, with_value, without_object, write
from tests.test_api import Api, api, api_database  # noqa: F401 - the API fixture

pytestmark = pytest.mark.integration

TOP_LEVEL = sorted({n.index for n in drive_needs("CST")} | {n.index for n in drive_needs("CSV")})


def texts(problems: list) -> list[str]:
    return [str(problem) for problem in problems]


def test_the_shipped_files_offer_everything() -> None:
    assert check_files(p.DEFAULT_EDS, p.DEFAULT_DBC, "CST") == []
    assert check_files(p.DEFAULT_EDS, p.DEFAULT_DBC, "CSV") == []


@pytest.mark.parametrize("index", TOP_LEVEL)
def test_each_missing_object_is_named_with_why(tmp_path: Path, index: int) -> None:
    eds = write(tmp_path, "drive.eds", without_object(eds_text(), index))
    needed_in = [mode for mode in ("CST", "CSV")
                 if any(n.index == index for n in drive_needs(mode))]
    for mode in needed_in:
        problems = check_eds(eds, mode)
        assert problems, mode
        assert all(pr.what.startswith(f"0x{index:04X}") and pr.problem == "missing"
                   and pr.why for pr in problems), texts(problems)


def test_every_problem_at_once(tmp_path: Path) -> None:
    # the vendor drive of the issue: one missing object per run, now all three at once
    text = eds_text()
    for index in (p.MAX_TORQUE, p.RATED_TORQUE, p.ERROR_CODE):
        text = without_object(text, index)
    text = with_value(text, "6071", "DataType", "0x0004")
    problems = texts(check_eds(write(tmp_path, "vendor.eds", text)))
    assert len(problems) == 4, problems
    assert any("0x6072 max torque: missing (needed: set from max_torque" in t for t in problems)
    assert any("0x6076 motor rated torque: missing (needed: read at bring-up" in t
               for t in problems)
    assert any("0x603F error code: missing" in t for t in problems)
    assert any("0x6071 target torque: data type INTEGER32, the bench needs INTEGER16" in t
               for t in problems)
    with pytest.raises(FileCheckError) as raised:
        BenchSpec("emulated-can", {"eds": str(tmp_path / "vendor.eds")})
    assert len(raised.value.problems) == 4
    assert "4 problem(s)" in str(raised.value)


def test_wrong_type_and_access(tmp_path: Path) -> None:
    text = with_value(eds_text(), "6041", "DataType", "0x0007")
    text = with_value(text, "6060", "AccessType", "ro")
    problems = texts(check_eds(write(tmp_path, "d.eds", text)))
    assert any("0x6041 statusword: data type UNSIGNED32, the bench needs UNSIGNED16" in t
               for t in problems), problems
    assert any("0x6060 modes of operation: not writable (AccessType=ro)" in t for t in problems)
    assert len(problems) == 2


def test_a_target_that_cannot_be_mapped(tmp_path: Path) -> None:
    eds = write(tmp_path, "d.eds", with_value(eds_text(), "6071", "PDOMapping", "0"))
    problems = texts(check_eds(eds, "CST"))
    assert problems == [f"eds {eds}: 0x6071 target torque: not mappable into RPDO1 "
                        f"(PDOMapping=0) (needed: the torque command, in RPDO1 every cycle (CST))"]
    assert check_eds(eds, "CSV") == []  # CSV does not map it


@pytest.mark.parametrize(("modes", "offered"), [("0x00000100", "CSV"),
                                                ("0x00000000", "neither CST nor CSV")])
def test_no_cyclic_synchronous_torque(tmp_path: Path, modes: str, offered: str) -> None:
    eds = write(tmp_path, "d.eds", with_value(eds_text(), "6502", "DefaultValue", modes))
    problems = texts(check_eds(eds, "CST"))
    assert len(problems) == 1 and "lacks cyclic synchronous torque (CST, bit 9)" in problems[0]
    assert f"offered: {offered}" in problems[0]
    assert (check_eds(eds, "CSV") == []) == (offered == "CSV")


def test_missing_and_unparsable_files_are_named(tmp_path: Path) -> None:
    bad_eds = write(tmp_path, "bad.eds", "[1000\nDataType=7\n")
    bad_dbc = write(tmp_path, "bad.dbc", "BO_ nonsense\n")
    assert texts(check_files(tmp_path / "no.eds", tmp_path / "no.dbc")) == [
        f"eds {tmp_path / 'no.eds'}: file: no such file",
        f"dbc {tmp_path / 'no.dbc'}: file: no such file"]
    problems = texts(check_files(bad_eds, bad_dbc))
    assert problems[0].startswith(f"eds {bad_eds}: file: does not parse: ")
    assert problems[1].startswith(f"dbc {bad_dbc}: file: does not parse: ")


def test_moved_frames_work_unless_they_take_a_canopen_id(tmp_path: Path) -> None:
    moved = write(tmp_path, "moved.dbc", with_frame_id(dbc_text(), 0x120, 0x121))
    assert check_dbc(moved) == []
    clash = write(tmp_path, "clash.dbc", with_frame_id(dbc_text(), 0x110, 0x181))
    assert texts(check_dbc(clash)) == [
        f"dbc {clash}: frame SprocketLeft: id 0x181 is the TPDO1 of node 1 (needed: the left "
        f"sprocket's speed and torque, every SYNC; an id of its own on the bus)"]
    assert check_dbc(clash, node_ids=(5, 6)) == []


def test_missing_frames_and_signals(tmp_path: Path) -> None:
    text = dbc_text().replace(" SG_ Angle :", " SG_ Winkel :").replace("SprocketRight",
                                                                       "ShaftRight")
    text = text.replace(" SG_ Counter : 40|8@1+", " SG_ Counter : 40|4@1+", 1)
    problems = texts(check_dbc(write(tmp_path, "d.dbc", text)))
    assert any("frame SprocketRight: missing (needed: the right sprocket's" in t
               for t in problems), problems
    assert any("frame SteeringWheel signal Angle: missing (needed: the steering-wheel angle"
               in t for t in problems)
    assert any("frame SprocketLeft signal Counter: must be 8-bit unsigned" in t
               for t in problems)
    assert len(problems) == 3


def test_the_cli(tmp_path: Path, run_cli: Callable) -> None:
    ok = run_cli("can", "check", "--eds", str(p.DEFAULT_EDS), "--dbc", str(p.DEFAULT_DBC))
    assert ok.code == 0 and "ok:" in ok.out
    eds = write(tmp_path, "d.eds", without_object(eds_text(), p.RATED_TORQUE))
    bad = run_cli("can", "check", "--eds", str(eds), "--mode", "csv")
    assert bad.code == 1
    assert "0x6076 motor rated torque: missing" in bad.out
    assert "1 problem(s)" in bad.out


def test_the_api_refuses_with_every_problem(api: Api, tmp_path: Path) -> None:  # noqa: F811
    text = without_object(without_object(eds_text(), p.RATED_TORQUE), p.ERROR_CODE)
    eds = write(tmp_path, "vendor.eds", text)
    config = {"eds": str(eds), "dbc": str(tmp_path / "missing.dbc")}
    detail = api.refused("POST", "/api/benches", 422, "0x6076 motor rated torque: missing",
                         loc=("body", "config", "eds"),
                         json={"name": "vendor", "kind": "emulated-can", "config": config})
    assert len(detail) == 3
    assert any(e["loc"] == ["body", "config", "dbc"] and "no such file" in e["msg"]
               for e in detail)
    api.ok("POST", "/api/benches", json={"name": "vendor", "kind": "emulated-can",
                                          "enabled": False})
    api.refused("PATCH", "/api/benches/vendor", 422, "0x603F error code: missing",
                loc=("body", "config", "eds"), json={"config": {"eds": str(eds)}})
    api.ok("DELETE", "/api/benches/vendor")


def test_the_docs_list_every_object_the_bench_needs() -> None:
    docs = (Path(__file__).parents[1] / "docs" / "can.md").read_text()
    for index in TOP_LEVEL:
        assert f"0x{index:04X}" in docs, f"0x{index:04X}"
    for frame, (_, signals) in SENSOR_FRAMES.items():
        assert f"`{frame}`" in docs and all(f"`{signal}`" in docs for signal in signals)


def test_an_eds_offering_only_profile_velocity(tmp_path: Path, run_cli: Callable) -> None:
    """PV is the velocity bench's fallback: a drive with 0x6502 = PV only passes the PV check,
    also with a target velocity that cannot be mapped (it then goes by SDO), and fails CSV
    naming what it offers; PV still needs 0x6072 mappable (the stop ramps it)."""
    pv_only = with_value(eds_text(), "6502", "DefaultValue", "0x00000004")
    eds = write(tmp_path, "pv.eds", pv_only)
    assert check_eds(eds, "PV") == []
    assert check_eds(write(tmp_path, "pv_sdo.eds",
                           with_value(pv_only, "60FF", "PDOMapping", "0")), "PV") == []
    problems = texts(check_eds(eds, "CSV"))
    assert len(problems) == 1
    assert "lacks cyclic synchronous velocity (CSV, bit 8); offered: PV" in problems[0]
    fixed_max = write(tmp_path, "pv_max.eds", with_value(pv_only, "6072", "PDOMapping", "0"))
    assert texts(check_eds(fixed_max, "PV")) == [
        f"eds {fixed_max}: 0x6072 max torque: not mappable into RPDO1 (PDOMapping=0) (needed: "
        f"set from max_torque at bring-up; in RPDO1, the stop ramps it to zero (PV))"]
    ok = run_cli("can", "check", "--eds", str(eds), "--mode", "pv")
    assert ok.code == 0 and "ok:" in ok.out and "in PV" in ok.out
    refused = run_cli("can", "check", "--eds", str(eds), "--mode", "csv")
    assert refused.code == 1 and "offered: PV" in refused.out
    no_pv = run_cli("can", "check", "--eds", str(p.DEFAULT_EDS), "--mode", "pv")
    assert no_pv.code == 1 and "lacks profile velocity (PV, bit 2)" in no_pv.out
