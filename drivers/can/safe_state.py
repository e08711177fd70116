"""The CAN bench's safe state, reached by the server's own path: for a worker that did not confirm
an e-stop (stuck, crashed) and was killed, so the drives may still hold their last command.

``disable_drives`` opens the bus itself (python-can, the bench's interface, channel and bitrate)
and, for each drive, writes the controlword *disable voltage* (0x6040 = 0x0000, an expedited SDO
download that a drive takes in any NMT state but STOPPED) and then sends NMT *stop* (a STOPPED
node processes no PDO, so no late cyclic command can enable it again). It does not wait for SDO
answers: the drives' own SYNC monitoring (0x1006, the loop's SYNCs stopped with the worker) is
their second line. It needs the bus on the server's machine; on any other, it says so.
"""

from __future__ import annotations

import logging

import can

from drivers.can import protocol as p
from drivers.can.config import CanBenchConfig
from drivers.can.unix_bus import open_bus

logger = logging.getLogger(__name__)

NMT_STOP = 0x02  # NMT command specifier: stop remote node
SDO_RX = 0x600  # COB-ID base of a node's SDO server (client -> server)
SDO_WRITE_2_BYTES = 0x2B  # expedited download of 2 bytes
CONTROLWORD = 0x6040


def disable_frames(node_id: int) -> list[can.Message]:
    """The frames that put one drive in its safe state: controlword disable voltage, NMT stop."""
    word = p.CW_DISABLE_VOLTAGE
    sdo = [SDO_WRITE_2_BYTES, CONTROLWORD & 0xFF, CONTROLWORD >> 8, 0, word & 0xFF, word >> 8,
           0, 0]
    return [can.Message(arbitration_id=SDO_RX + node_id, data=sdo, is_extended_id=False),
            can.Message(arbitration_id=0x000, data=[NMT_STOP, node_id], is_extended_id=False)]


def disable_drives(config: CanBenchConfig) -> str:
    """Disable both drives over a bus of our own; what was done (or why it could not be)."""
    try:
        bus = open_bus(config.interface, config.channel, config.bitrate)
    except Exception as exc:  # noqa: BLE001 - python-can raises many kinds here
        return (f"CAN safe state NOT reached: cannot open {config.interface} {config.channel!r} "
                f"({type(exc).__name__}: {exc})")
    try:
        for node_id in config.node_ids:
            for frame in disable_frames(node_id):
                bus.send(frame, timeout=0.05)
    except Exception as exc:  # noqa: BLE001
        return f"CAN safe state NOT reached: send failed ({type(exc).__name__}: {exc})"
    finally:
        bus.shutdown()
    ids = ", ".join(str(n) for n in config.node_ids)
    logger.warning("CAN safe state: disable voltage and NMT stop sent to nodes %s", ids)
    return f"CAN safe state: disable voltage and NMT stop sent to nodes {ids} on {config.channel}"
