"""A CAN bus between the processes of one machine: a python-can bus over Unix-domain sockets.

python-can's ``virtual`` bus stays inside one process. Its ``udp_multicast`` crosses processes,
but here it goes out on the network interface (loopback has no multicast), every bus hears
its own frames back, every process on the group's port hears the traffic, and it promises no
order. This bus, interface ``"unix"``, keeps a channel to the machine and to the processes
that name it:

    bus = can.Bus(interface="unix", channel="bench-1")  # by the "can.interface" entry point
    bus = open_bus("unix", "bench-1", 1_000_000)  # the same, where it is not installed

Every bus on channel C listens on a SOCK_SEQPACKET socket in the channel's directory
(``<tempdir>/trackbench-can/C/``, or C itself if it is an absolute path) and, when it opens,
connects to each bus already there (one at a time, under the directory's lock file, so each
pair has exactly one connection). A frame sent goes to every other bus on the channel, once,
and each sees the frames of one sender in the order it sent them (not its own, unless
``receive_own_messages``). A peer that closes, or whose process dies, drops out. There is no
arbitration and no bitrate: a frame takes as long as a socket write. A receiver that reads
nothing (a stopped process) fills its connection's buffer (about 280 frames); a send to it then
waits ``send_timeout`` (0.1 s) and raises CanOperationError, as a CAN controller whose frames
nobody takes ends in an error, never blocking the sender for good.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import itertools
import os
import select
import socket
import struct
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import can
import canopen
from can import BusABC, CanProtocol, Message

INTERFACE = "unix"
_FRAME = struct.Struct("<dIBB")  # send time (s, time.time()), arbitration id, flags, dlc
_EXTENDED, _REMOTE, _ERROR, _FD, _BRS, _ESI = (1 << n for n in range(6))
_MAX_FRAME = _FRAME.size + 64
_LOCK_NAME = ".lock"
_SOCKET_PATH_MAX = 107  # sun_path, less its terminating NUL
_names = itertools.count()


def channel_directory(channel: str) -> Path:
    """The directory in which the buses of ``channel`` meet."""
    if not isinstance(channel, str) or not channel or channel in (".", ".."):
        raise can.CanInitializationError(f"channel: must name the bus, got {channel!r}")
    if os.path.isabs(channel):
        return Path(channel)
    if "/" in channel:
        raise can.CanInitializationError(
            f"channel: a name without '/' or an absolute directory, got {channel!r}")
    return Path(tempfile.gettempdir()) / "trackbench-can" / channel


def encode(msg: Message) -> bytes:
    flags = (_EXTENDED * msg.is_extended_id | _REMOTE * msg.is_remote_frame
             | _ERROR * msg.is_error_frame | _FD * msg.is_fd | _BRS * msg.bitrate_switch
             | _ESI * msg.error_state_indicator)
    return _FRAME.pack(time.time(), msg.arbitration_id, flags, msg.dlc) + bytes(msg.data)


def decode(data: bytes, channel: str) -> Message:
    sent, arbitration_id, flags, dlc = _FRAME.unpack_from(data)
    return Message(timestamp=sent, arbitration_id=arbitration_id,
                   is_extended_id=bool(flags & _EXTENDED), is_remote_frame=bool(flags & _REMOTE),
                   is_error_frame=bool(flags & _ERROR), is_fd=bool(flags & _FD),
                   bitrate_switch=bool(flags & _BRS), error_state_indicator=bool(flags & _ESI),
                   dlc=dlc, data=data[_FRAME.size:], channel=channel, check=False)


@contextlib.contextmanager
def _locked(directory: Path):
    """The channel directory's lock, held: one bus joins or leaves at a time."""
    while True:
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        try:
            fd = os.open(directory / _LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o600)
        except FileNotFoundError:  # the last bus just removed the directory: again
            continue
        fcntl.flock(fd, fcntl.LOCK_EX)
        if os.fstat(fd).st_nlink:  # not a lock file the last bus removed while we waited
            break
        os.close(fd)
    try:
        yield
    finally:
        os.close(fd)


def _connect(path: str) -> socket.socket | None:
    """A connection to the bus listening at ``path``; None (and its socket file removed) if
    that bus died. Under the directory's lock."""
    peer = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        peer.connect(path)
    except (ConnectionRefusedError, FileNotFoundError):
        peer.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        return None
    return peer


def _stale(path: str) -> bool:
    """No bus listens at ``path`` (its file is removed then). Under the directory's lock."""
    peer = _connect(path)
    if peer is None:
        return True
    peer.close()
    return False


class UnixBus(BusABC):
    """The ``unix`` interface (see the module docstring). ``bitrate`` is accepted and unused."""

    def __init__(self, channel: str, receive_own_messages: bool = False, fd: bool = True,
                 send_timeout: float = 0.1, **kwargs: Any) -> None:
        kwargs.pop("bitrate", None)
        super().__init__(channel, **kwargs)
        self.send_timeout = send_timeout
        self.channel_info = f"unix channel {channel!r}"
        self._channel = channel
        self._own = receive_own_messages
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._directory = channel_directory(channel)
        self._path = self._directory / f"{os.getpid()}-{next(_names)}"
        if len(os.fsencode(self._path)) > _SOCKET_PATH_MAX:
            raise can.CanInitializationError(
                f"channel: the socket path {self._path} is longer than {_SOCKET_PATH_MAX} bytes")
        self._peers: tuple[socket.socket, ...] = ()  # replaced, never changed in place
        self._peers_lock = threading.Lock()
        self._received: list[bytes] = []  # read from several peers at once, not yet returned
        self._own_frames: list[bytes] = []
        self._poll = select.poll()
        self._closed = False
        try:
            self._listener = self._join()
        except OSError as exc:
            raise can.CanInitializationError(f"cannot join {self.channel_info}: {exc}") from exc
        self._poll.register(self._listener, select.POLLIN)

    def _join(self) -> socket.socket:
        with _locked(self._directory):
            listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            listener.bind(os.fspath(self._path))
            listener.listen(64)
            listener.setblocking(False)
            for entry in os.scandir(self._directory):
                if entry.name == _LOCK_NAME or entry.path == os.fspath(self._path):
                    continue
                peer = _connect(entry.path)
                if peer is not None:
                    self._add_peer(peer)
        return listener

    def _add_peer(self, peer: socket.socket) -> None:
        with self._peers_lock:
            self._peers = (*self._peers, peer)
        self._poll.register(peer, select.POLLIN)

    def _drop_peer(self, peer: socket.socket) -> None:
        with self._peers_lock:
            if peer not in self._peers:
                return
            self._peers = tuple(p for p in self._peers if p is not peer)
        with contextlib.suppress(KeyError, ValueError):
            self._poll.unregister(peer)
        peer.close()

    def _accept(self) -> None:
        """Take the buses that connected since (the listener does not block)."""
        while True:
            try:
                peer, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # closed under us by shutdown()
                return
            peer.setblocking(True)
            self._add_peer(peer)

    def send(self, msg: Message, timeout: float | None = None) -> None:
        """To every other bus; ``timeout`` (default ``send_timeout``) bounds the wait for a
        peer whose buffer is full: then CanOperationError, the others have the frame."""
        if self._closed:
            raise can.CanOperationError(f"{self.channel_info}: the bus is shut down")
        if msg.is_fd and self._can_protocol is not CanProtocol.CAN_FD:
            raise can.CanOperationError("cannot send a CAN FD frame on a bus without CAN FD")
        self._accept()
        data = encode(msg)
        full = 0
        for peer in self._peers:
            try:
                if not self._send_to(peer, data, self.send_timeout if timeout is None
                                     else timeout):
                    full += 1
            except OSError as exc:
                if exc.errno not in (errno.EPIPE, errno.ECONNRESET, errno.EBADF):
                    raise can.CanOperationError(f"{self.channel_info}: send failed: {exc}"
                                                ) from exc
                self._drop_peer(peer)  # that bus is gone
        if self._own:
            self._own_frames.append(data)
        if full:
            raise can.CanOperationError(f"{self.channel_info}: {full} bus(es) read nothing, "
                                        f"their buffers full (frame not delivered to them)")

    @staticmethod
    def _send_to(peer: socket.socket, data: bytes, timeout: float) -> bool:
        """One frame to one peer, waiting up to ``timeout`` s for room; False if none came."""
        try:
            peer.send(data, socket.MSG_DONTWAIT)
            return True
        except BlockingIOError:
            pass
        wait = select.poll()
        wait.register(peer, select.POLLOUT)
        if not wait.poll(max(0, round(timeout * 1000))):
            return False
        peer.send(data, socket.MSG_DONTWAIT)
        return True

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        if self._own_frames:
            return decode(self._own_frames.pop(0), self._channel), False
        if not self._received:
            self._read(timeout)
        if not self._received:
            return None, False
        return decode(self._received.pop(0), self._channel), False

    def _read(self, timeout: float | None) -> None:
        """Wait up to ``timeout`` s for frames; what arrived goes to ``_received``."""
        ms = None if timeout is None else max(0, round(timeout * 1000))
        try:
            events = self._poll.poll(ms)
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: poll failed: {exc}") from exc
        by_fd = {peer.fileno(): peer for peer in self._peers}
        for fd, _ in events:
            if fd == self._listener.fileno():
                self._accept()
                continue
            peer = by_fd.get(fd)
            if peer is None:
                continue
            try:
                data = peer.recv(_MAX_FRAME)
            except OSError:
                data = b""
            if data:
                self._received.append(data)
            else:  # end of file: that bus closed or its process died
                self._drop_peer(peer)

    @property
    def peers(self) -> int:
        """How many other buses this one is connected to."""
        self._accept()
        return len(self._peers)

    def fileno(self) -> int:
        return -1  # several sockets: python-can's notifier reads it from a thread

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        super().shutdown()
        with self._peers_lock:
            peers, self._peers = self._peers, ()
        for peer in peers:
            peer.close()
        listener = getattr(self, "_listener", None)  # None: __init__ failed to join
        if listener is None:
            return
        with contextlib.suppress(OSError), _locked(self._directory):
            listener.close()
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self._path)
            left = [e for e in os.scandir(self._directory) if e.name != _LOCK_NAME]
            if all(_stale(entry.path) for entry in left):  # the last one out: no directory
                os.unlink(self._directory / _LOCK_NAME)
                self._directory.rmdir()


def open_bus(interface: str, channel: str, bitrate: int) -> BusABC:
    """python-can's ``can.Bus`` for any interface, this module's ``unix`` included (can.Bus
    finds it by the ``can.interface`` entry point of an installed trackbench; this works
    without)."""
    if interface == INTERFACE:
        return UnixBus(channel, bitrate=bitrate)
    return can.Bus(interface=interface, channel=channel, bitrate=bitrate)


def connect(network: canopen.Network, interface: str, channel: str, bitrate: int) -> None:
    """``network.connect`` on ``open_bus``'s bus."""
    network.bus = open_bus(interface, channel, bitrate)
    network.connect()
