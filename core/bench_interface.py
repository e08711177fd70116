"""What the two-layer loop needs from a bench and a clock.

The loop (core/loop.py) only talks to these protocols, so the emulated bench in virtual time
(drivers/emulated.py) and CAN drives in real time (drivers/can/) plug in unchanged; which bench
a run gets is drivers/registry.py's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol

from core.pair import Pair


class BenchSample(NamedTuple):
    """One reading of the bench's sensors, in SI units.

    A NamedTuple rather than a frozen dataclass: the loop builds one every period and a
    NamedTuple costs a fraction to build. Read it by field name; it is also a tuple.
    """

    time: float  # s, on the loop's clock
    sprocket_speed: Pair  # rad/s, measured at each sprocket shaft
    sprocket_torque: Pair  # N·m, torque flange: the vehicle's drive torque into each shaft
    steering_angle: float  # rad, steering-wheel angle sensor (positive = left)
    faults: tuple[str, ...] = ()  # drive or sensor faults, empty if none


class Bench(Protocol):
    """Sensors in, load-motor torque commands out (both sides).

    Lifecycle (ros2_control's configure -> activate -> deactivate -> cleanup): constructing a
    bench configures it and touches no hardware; ``activate()`` brings it up (a CAN bench opens
    the bus and enables the drives); the loop then reads, writes and finally stops it;
    ``deactivate()`` stops it if the loop did not and ends its cyclic exchange; ``close()``
    deactivates and frees what it holds. ``with bench:`` activates on entry and closes on exit.
    The loop (core/loop.py) only reads, writes and stops: the lifecycle is its owner's.
    """

    def read(self) -> BenchSample:
        """The latest sample at the clock's current time."""
        ...

    def write(self, torque_command: Pair) -> None:
        """Command each load motor's torque (N·m at the sprocket, opposing the vehicle when > 0)."""
        ...

    def stop(self) -> None:
        """Ramp torque to zero and disable the drives (e-stop / end of run)."""
        ...

    def halt(self) -> str:
        """Stop from a thread other than the loop's (an e-stop that must not wait for a loop
        that may be stuck): thread-safe and idempotent, later writes are ignored; returns what
        it did, for the operator."""
        ...

    def activate(self) -> None:
        """Bring the bench up, ready for read() and write() (idempotent while active)."""
        ...

    def deactivate(self) -> None:
        """Stop if not yet stopped and end the cyclic exchange (idempotent)."""
        ...

    def close(self) -> None:
        """Deactivate if active and release the bench's resources (idempotent)."""
        ...

    def __enter__(self) -> Bench:
        """activate(), then the bench."""
        ...

    def __exit__(self, *exc: object) -> None:
        """close()."""
        ...


class Clock(Protocol):
    """Time source of the loop: virtual (as fast as possible) or real time."""

    def now(self) -> float: ...

    def wait_until(self, t: float) -> None:
        """Return at time t (a virtual clock just jumps there)."""
        ...


@dataclass
class VirtualClock:
    """A clock that jumps: runs the loop as fast as the computer allows, deterministically."""

    t: float = 0.0

    def now(self) -> float:
        return self.t

    def wait_until(self, t: float) -> None:
        if t > self.t:
            self.t = t
