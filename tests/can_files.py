"""EDS and DBC fixtures made from the shipped files by editing their text (tests/test_can_*)."""

from __future__ import annotations

import re
from pathlib import Path

from drivers.can.protocol import DEFAULT_DBC, DEFAULT_EDS


def eds_text() -> str:
    return DEFAULT_EDS.read_text()


def without_object(text: str, index: int) -> str:
    """The EDS without object ``index`` (its section and its sub-index sections)."""
    name = f"{index:04X}"
    return re.sub(rf"^\[{name}(sub[0-9A-Fa-f]+)?\]\n(?:(?!\[).*\n)*", "", text, flags=re.M)


def with_value(text: str, section: str, key: str, value: str) -> str:
    """The EDS with ``key=value`` in ``[section]`` (e.g. "6071", "DataType", "0x0004")."""
    pattern = rf"(^\[{section}\]\n(?:(?!\[).*\n)*?){key}=.*$"
    changed, count = re.subn(pattern, rf"\g<1>{key}={value}", text, count=1, flags=re.M)
    assert count == 1, f"[{section}] {key} not in the EDS"
    return changed


def dbc_text() -> str:
    return DEFAULT_DBC.read_text()


def with_frame_id(text: str, old: int, new: int) -> str:
    """The DBC with frame ``old`` moved to id ``new`` (its messages, comments, attributes)."""
    changed = re.sub(rf"\b(BO_|CM_ BO_|CM_ SG_|BO_ \"GenMsgCycleTime\"|VAL_) {old}\b",
                     rf"\g<1> {new}", text)
    changed = changed.replace(f'BA_ "GenMsgCycleTime" BO_ {old} ',
                              f'BA_ "GenMsgCycleTime" BO_ {new} ')
    assert changed != text
    return changed


def write(directory: Path, name: str, text: str) -> Path:
    path = directory / name
    path.write_text(text)
    return path
