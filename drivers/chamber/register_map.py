"""The chamber PLC's register map: which holding register carries which signal, and how.

A map is a YAML file (``default_map.yaml`` beside this module is the emulated PLC's, and the
template for a real one). Loading it checks everything at once and raises one
:class:`RegisterMapError` that lists every problem, so a lab fixes its map in one pass.

Engineering value = raw * scale + offset. Bytes inside a register are big-endian (Modbus); for the
32-bit types ``word_order`` says which register comes first (big: the high word, at the lower
address).
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import yaml

from core.validation import check_flag, in_range

DEFAULT_MAP_PATH = Path(__file__).with_name("default_map.yaml")

# type name -> (struct format of the whole value, registers)
TYPES: dict[str, tuple[str, int]] = {
    "uint16": (">H", 1),
    "int16": (">h", 1),
    "uint32": (">I", 2),
    "int32": (">i", 2),
    "float32": (">f", 2),
}
INTEGER_TYPES = ("uint16", "int16", "uint32", "int32")
KINDS = ("number", "switch", "enum", "bits", "counter")
ACCESS = ("r", "rw")
WORD_ORDERS = ("big", "little")

# The signals the driver needs: name -> (kind, access, unit or None for any).
REQUIRED_SIGNALS: dict[str, tuple[str, str, str | None]] = {
    "temperature_setpoint": ("number", "rw", "degC"),
    "humidity_setpoint": ("number", "rw", "%"),
    "salt_spray": ("switch", "rw", None),
    "sand_dust": ("switch", "rw", None),
    "run": ("switch", "rw", None),
    "temperature": ("number", "r", "degC"),
    "humidity": ("number", "r", "%"),
    "state": ("enum", "r", None),
    "alarms": ("bits", "r", None),
    "heartbeat": ("counter", "r", None),
}

SIGNAL_KEYS = {"name", "address", "type", "access", "kind", "scale", "offset", "unit", "min",
               "max", "word_order", "states", "bits"}
MAP_KEYS = {"name", "word_order", "signals"}
MAX_ADDRESS = 65535

Value = float | bool | str | frozenset[str] | int


class RegisterMapError(ValueError):
    """A register map that cannot be used; ``problems`` lists every reason."""

    def __init__(self, source: str, problems: Sequence[str]) -> None:
        self.source = source
        self.problems = tuple(problems)
        listed = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"register map {source}: {len(self.problems)} problem(s):\n{listed}")


@dataclass(frozen=True)
class Signal:
    """One signal of the map (checked by :func:`parse_register_map`, not here)."""

    name: str
    address: int
    type: str
    access: str
    kind: str = "number"
    scale: float = 1.0
    offset: float = 0.0
    unit: str = ""
    min: float | None = None
    max: float | None = None
    word_order: str = "big"
    states: Mapping[int, str] = field(default_factory=dict)
    bits: Mapping[int, str] = field(default_factory=dict)

    @property
    def width(self) -> int:
        """Registers the signal spans."""
        return TYPES[self.type][1]

    @property
    def end(self) -> int:
        """The address after the signal's last register."""
        return self.address + self.width

    @property
    def writable(self) -> bool:
        return self.access == "rw"

    def _raw_to_registers(self, raw: int | float) -> list[int]:
        data = struct.pack(TYPES[self.type][0], raw)
        words = [int.from_bytes(data[i:i + 2], "big") for i in range(0, len(data), 2)]
        return words[::-1] if self.word_order == "little" else words

    def _registers_to_raw(self, registers: Sequence[int]) -> int | float:
        words = list(registers)[::-1] if self.word_order == "little" else list(registers)
        data = b"".join(int(w).to_bytes(2, "big") for w in words)
        return struct.unpack(TYPES[self.type][0], data)[0]

    def _word(self, registers: Sequence[int]) -> int:
        """The registers as one unsigned integer (for bit words)."""
        words = list(registers)[::-1] if self.word_order == "little" else list(registers)
        return int.from_bytes(b"".join(int(w).to_bytes(2, "big") for w in words), "big")

    def encode(self, value: Any) -> list[int]:
        """The registers that carry ``value``; ValueError naming the signal if it cannot."""
        if self.kind == "number":
            number = in_range(self.name, value, self.min, self.max, unit=self.unit)
            raw: int | float = (number - self.offset) / self.scale
            if self.type != "float32":
                raw = round(raw)
            return self._raw_to_registers(raw)
        if self.kind == "switch":
            return self._raw_to_registers(int(check_flag(self.name, value)))
        if self.kind == "enum":
            codes = {name: code for code, name in self.states.items()}
            if value not in codes:
                raise ValueError(f"{self.name}: must be one of {sorted(codes)}, got {value!r}")
            return self._raw_to_registers(codes[value])
        if self.kind == "bits":
            positions = {name: bit for bit, name in self.bits.items()}
            unknown = sorted(set(value) - set(positions))
            if unknown:
                raise ValueError(f"{self.name}: unknown bit(s) {unknown}")
            word = sum(1 << positions[name] for name in value)
            data = word.to_bytes(2 * self.width, "big")
            words = [int.from_bytes(data[i:i + 2], "big") for i in range(0, len(data), 2)]
            return words[::-1] if self.word_order == "little" else words
        low, high = raw_limits(self.type)  # counter: wraps
        return self._raw_to_registers((int(value) - low) % (high - low + 1) + low)

    def decode(self, registers: Sequence[int]) -> Value:
        """The value the registers carry; ValueError naming the signal for garbage."""
        if len(registers) != self.width:
            raise ValueError(f"{self.name}: expected {self.width} register(s), got "
                             f"{len(registers)}")
        if self.kind == "bits":
            word = self._word(registers)
            return frozenset(self.bits.get(bit, f"bit{bit}")
                             for bit in range(16 * self.width) if word >> bit & 1)
        raw = self._registers_to_raw(registers)
        if self.kind == "counter":
            return int(raw)
        if self.kind == "switch":
            if raw not in (0, 1):
                raise ValueError(f"{self.name}: register {self.address} reads {raw}, "
                                 "expected 0 or 1")
            return bool(raw)
        if self.kind == "enum":
            if raw not in self.states:
                raise ValueError(f"{self.name}: register {self.address} reads {raw}, not a "
                                 f"state of the map ({sorted(self.states)})")
            return self.states[int(raw)]
        value = raw * self.scale + self.offset
        if not math.isfinite(value) or not self.min <= value <= self.max:
            raise ValueError(f"{self.name}: register {self.address} reads {value:g} "
                             f"{self.unit}, outside the map's range {self.min:g}..{self.max:g}")
        return float(value)


@dataclass(frozen=True)
class RegisterMap:
    """A checked register map. ``sha256`` identifies the file (for the run record)."""

    name: str
    signals: tuple[Signal, ...]
    source: str = "<dict>"
    sha256: str = ""

    def __getitem__(self, name: str) -> Signal:
        for signal in self.signals:
            if signal.name == name:
                return signal
        raise KeyError(name)

    def __contains__(self, name: object) -> bool:
        return any(signal.name == name for signal in self.signals)

    @property
    def setpoints(self) -> tuple[Signal, ...]:
        """The writable signals."""
        return tuple(s for s in self.signals if s.writable)

    def blocks(self, signals: Iterable[Signal] | None = None,
               max_registers: int = 120) -> list[tuple[Signal, ...]]:
        """``signals`` (default all) grouped into runs of adjacent registers, each short enough
        for one request: one read (function 3) or write (function 16) per run."""
        ordered = sorted(self.signals if signals is None else signals, key=lambda s: s.address)
        runs: list[list[Signal]] = []
        for signal in ordered:
            run = runs[-1] if runs else None
            if run and run[-1].end == signal.address and signal.end - run[0].address <= \
                    max_registers:
                run.append(signal)
            else:
                runs.append([signal])
        return [tuple(run) for run in runs]


def raw_limits(type_name: str) -> tuple[float, float]:
    """The smallest and largest raw value a type holds."""
    return {
        "uint16": (0, 0xFFFF),
        "int16": (-0x8000, 0x7FFF),
        "uint32": (0, 0xFFFFFFFF),
        "int32": (-0x80000000, 0x7FFFFFFF),
        "float32": (-3.4e38, 3.4e38),
    }[type_name]


def load_register_map(path: str | Path | None = None) -> RegisterMap:
    """Load and check a YAML map (default: the emulated PLC's); RegisterMapError lists every
    problem."""
    path = Path(path) if path is not None else DEFAULT_MAP_PATH
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise RegisterMapError(str(path), [f"cannot read the file: {exc.strerror}"]) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise RegisterMapError(str(path), [f"not valid YAML: {exc}"]) from None
    return parse_register_map(data, str(path), hashlib.sha256(text).hexdigest())


def parse_register_map(data: Any, source: str = "<dict>", sha256: str = "") -> RegisterMap:
    """Check a map given as plain data (the parsed YAML); RegisterMapError lists every problem."""
    if not isinstance(data, Mapping):
        raise RegisterMapError(source, ["must be a mapping with 'signals'"])
    problems = [f"unknown key {key!r}" for key in sorted(set(data) - MAP_KEYS, key=str)]
    word_order = data.get("word_order", "big")
    if word_order not in WORD_ORDERS:
        problems.append(f"word_order: must be 'big' or 'little', got {word_order!r}")
        word_order = "big"
    entries = data.get("signals")
    if not isinstance(entries, list) or not entries:
        raise RegisterMapError(source, [*problems, "signals: must be a non-empty list"])
    signals, rejected = [], set()
    for index, entry in enumerate(entries):
        signal = _parse_signal(index, entry, word_order, problems)
        if signal is not None:
            signals.append(signal)
        elif isinstance(entry, Mapping):  # not to be reported missing as well
            rejected.add(entry.get("name"))
    problems += _duplicates(signals) + _overlaps(signals) + _missing_or_wrong(signals, rejected)
    if problems:
        raise RegisterMapError(source, problems)
    if not sha256:
        sha256 = hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()
    return RegisterMap(str(data.get("name", "")), tuple(signals), source, sha256)


def _parse_signal(index: int, entry: Any, word_order: str, problems: list[str]) -> Signal | None:
    """One signal with its problems appended; None when not even its name, address and type are
    usable (a signal with other problems still takes part in the overlap and duplicate checks)."""
    if not isinstance(entry, Mapping):
        problems.append(f"signals[{index}]: must be a mapping, got {entry!r}")
        return None
    name = entry.get("name")
    where = f"signals[{index}] ({name})" if isinstance(name, str) else f"signals[{index}]"
    found: list[str] = []  # this signal's problems
    if not isinstance(name, str) or not name.isidentifier():
        found.append(f"name: must be an identifier, got {name!r}")
    address = entry.get("address")
    if isinstance(address, bool) or not isinstance(address, int) or \
            not 0 <= address <= MAX_ADDRESS:
        found.append(f"address: must be an integer 0..{MAX_ADDRESS}, got {address!r}")
    type_name = entry.get("type")
    if type_name not in TYPES:
        found.append(f"type: unknown type {type_name!r} (one of {', '.join(TYPES)})")
    usable = not found
    found += [f"unknown key {key!r}" for key in sorted(set(entry) - SIGNAL_KEYS, key=str)]
    access = entry.get("access")
    if access not in ACCESS:
        found.append(f"access: must be 'r' or 'rw', got {access!r}")
    kind = entry.get("kind", "number")
    if kind not in KINDS:
        found.append(f"kind: must be one of {', '.join(KINDS)}, got {kind!r}")
    order = entry.get("word_order", word_order)
    if order not in WORD_ORDERS:
        found.append(f"word_order: must be 'big' or 'little', got {order!r}")
    if not usable:
        problems += [f"{where}: {p}" for p in found]
        return None
    signal = Signal(name, address, type_name, str(access), str(kind), word_order=str(order),
                    unit=str(entry.get("unit", "")))
    if kind in KINDS:  # the kind's own fields need a known kind
        checks = {"number": _number_fields, "enum": _enum_fields, "bits": _bits_fields}
        fields, more = checks.get(kind, _integer_only)(signal, entry)
        signal = replace(signal, **fields)
        found += more
    if address + signal.width - 1 > MAX_ADDRESS:
        found.append(f"address: {address} + {signal.width} registers passes {MAX_ADDRESS}")
    problems += [f"{where}: {p}" for p in found]
    return signal


def _number(entry: Mapping, key: str, default: float | None, found: list[str]) -> float | None:
    value = entry.get(key, default)
    if value is None or isinstance(value, bool) or not isinstance(value, (int, float)) or \
            not math.isfinite(value):
        found.append(f"{key}: must be a finite number, got {value!r}")
        return None
    return float(value)


def _number_fields(signal: Signal, entry: Mapping) -> tuple[dict, list[str]]:
    found: list[str] = []
    scale = _number(entry, "scale", 1.0, found)
    offset = _number(entry, "offset", 0.0, found)
    low = _number(entry, "min", None, found)
    high = _number(entry, "max", None, found)
    if scale == 0.0:
        found.append("scale: must not be 0")
    if found:
        return {}, found
    if low >= high:
        found.append(f"range: min ({low:g}) must be below max ({high:g})")
    raw_low, raw_high = raw_limits(signal.type)
    ends = sorted(((low - offset) / scale, (high - offset) / scale))
    if ends[0] < raw_low or ends[1] > raw_high:
        found.append(f"range: {low:g}..{high:g} {signal.unit} does not fit a {signal.type} at "
                     f"scale {scale:g} (raw {raw_low:g}..{raw_high:g})")
    return {"scale": scale, "offset": offset, "min": low, "max": high}, found


def _integer_only(signal: Signal, entry: Mapping) -> tuple[dict, list[str]]:
    if signal.type not in INTEGER_TYPES:
        return {}, [f"type: a {signal.kind} needs an integer type, got {signal.type}"]
    return {}, []


def _named_codes(entry: Mapping, key: str, low: int, high: int) -> tuple[dict, list[str]]:
    codes = entry.get(key)
    if not isinstance(codes, Mapping) or not codes:
        return {}, [f"{key}: must be a non-empty mapping of number -> name"]
    found = [f"{key}: {code!r} must be an integer {low}..{high}" for code in codes
             if isinstance(code, bool) or not isinstance(code, int) or not low <= code <= high]
    names = list(codes.values())
    found += [f"{key}: name {name!r} must be an identifier" for name in names
              if not isinstance(name, str) or not name.isidentifier()]
    found += [f"{key}: name {name!r} given twice" for name in sorted(
        {n for n in names if isinstance(n, str) and names.count(n) > 1})]
    return dict(codes), found


def _enum_fields(signal: Signal, entry: Mapping) -> tuple[dict, list[str]]:
    _, found = _integer_only(signal, entry)
    if found:
        return {}, found
    low, high = raw_limits(signal.type)
    states, found = _named_codes(entry, "states", int(low), int(high))
    return {"states": states}, found


def _bits_fields(signal: Signal, entry: Mapping) -> tuple[dict, list[str]]:
    _, found = _integer_only(signal, entry)
    if found:
        return {}, found
    bits, found = _named_codes(entry, "bits", 0, 16 * signal.width - 1)
    return {"bits": bits}, found


def _duplicates(signals: list[Signal]) -> list[str]:
    names = [s.name for s in signals]
    return [f"signal {name!r} defined {names.count(name)} times"
            for name in sorted({n for n in names if names.count(n) > 1})]


def _overlaps(signals: list[Signal]) -> list[str]:
    ordered = sorted(signals, key=lambda s: s.address)
    found = []
    for i, first in enumerate(ordered):
        for second in ordered[i + 1:]:
            if second.address >= first.end:
                break
            shared = f"{second.address}-{min(first.end, second.end) - 1}"
            found.append(f"signals {first.name!r} and {second.name!r} overlap at register(s) "
                         f"{shared}")
    return found


def _missing_or_wrong(signals: list[Signal], rejected: set) -> list[str]:
    """Required signals absent or of the wrong kind (those already rejected are not repeated)."""
    by_name = {s.name: s for s in signals}
    found = []
    for name, (kind, access, unit) in REQUIRED_SIGNALS.items():
        signal = by_name.get(name)
        if name in rejected:
            continue
        want = f"{kind}, access {access}" + (f", unit {unit}" if unit else "")
        if signal is None:
            found.append(f"missing required signal {name!r} ({want})")
        elif signal.kind != kind or signal.access != access or (unit and signal.unit != unit):
            found.append(f"signal {name!r}: must be {want}; the map has {signal.kind}, access "
                         f"{signal.access}" + (f", unit {signal.unit!r}" if unit else ""))
    return found
