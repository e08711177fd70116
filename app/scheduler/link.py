"""The worker link: the listening socket, each worker's authentication and hello, and one
reader thread per worker.

``WorkerListener`` accepts connections on its address (an *accept* thread), authenticates each
with the shared key and takes its ``Hello`` within HANDSHAKE_TIMEOUT (a thread per new
connection). It asks ``admit`` to take the worker (``admit`` sends the ``Welcome``) or say why
not (a ``Reject``, sent here), then reads the worker's messages on that same thread for as long
as it is connected: it keeps the link's liveness (``last_seen``) and run clock origins
(``Started``), hands every other message to ``deliver`` and reports the end of the connection
to ``lost``. A message that is not one (another version, garbage) is logged and skipped; the
reader goes on.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection, answer_challenge, deliver_challenge

from app import protocol
from app.protocol import Heartbeat, Hello, Reject, Started

logger = logging.getLogger(__name__)

HANDSHAKE_TIMEOUT = 5.0  # s for a new connection to authenticate and say hello
ACCEPT_POLL = 0.5  # s: how soon the accept thread sees stop()


class WorkerLink:
    """One connected worker: its connection, socket (to unblock it) and what it told us."""

    def __init__(self, conn: Connection, sock: socket.socket, hello: Hello) -> None:
        self.conn, self.sock, self.bench = conn, sock, hello.bench
        self.info = hello.info()
        self.last_seen = time.monotonic()
        self.t0: dict[int, float | None] = {}  # run id -> wall time of its loop time 0
        self._send_lock = threading.Lock()
        self.closed = False

    def send(self, message: protocol.ServerMessage) -> bool:
        """Send, or return False if the connection is gone (its reader then reports it)."""
        try:
            with self._send_lock:
                protocol.send(self.conn, message)
            return True
        except (OSError, ValueError) as exc:
            logger.warning("bench %s: send to worker failed: %s", self.bench, exc)
            self.kill()
            return False

    def kill(self) -> None:
        """Break the connection: its reader sees EOF and reports the worker lost."""
        shutdown_socket(self.sock)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.kill()
            self.conn.close()
            self.sock.close()


Admit = Callable[[WorkerLink, Hello], Reject | None]  # None: welcomed and attached
Deliver = Callable[[WorkerLink, protocol.WorkerMessage], None]
Lost = Callable[[WorkerLink, str], None]


class WorkerListener:
    """Takes worker connections on ``bind`` (see the module docstring)."""

    def __init__(self, bind: tuple[str, int], authkey: bytes, *, admit: Admit,
                 deliver: Deliver, lost: Lost, stopping: threading.Event) -> None:
        self.authkey = authkey
        self._admit, self._deliver, self._lost = admit, deliver, lost
        self._stopping = stopping
        family = socket.AF_INET6 if ":" in bind[0] else socket.AF_INET
        self._server = socket.create_server(bind, family=family)
        self._server.settimeout(ACCEPT_POLL)
        self._threads: list[threading.Thread] = []

    @property
    def address(self) -> tuple[str, int]:
        host, port = self._server.getsockname()[:2]
        return host, port

    def start(self) -> None:
        self._thread(self._accept_loop, "scheduler-accept")

    def join(self, timeout: float) -> None:
        for thread in list(self._threads):
            thread.join(timeout)
        self._server.close()

    def _thread(self, target: Callable, name: str, *args: object) -> None:
        thread = threading.Thread(target=target, name=name, args=args, daemon=True)
        thread.start()
        self._threads.append(thread)

    def _accept_loop(self) -> None:
        while not self._stopping.is_set():
            try:
                sock, peer = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self._thread(self._serve, f"scheduler-hello-{peer[1]}", sock, peer)

    def _serve(self, sock: socket.socket, peer: tuple) -> None:
        link = self._handshake(sock, peer)
        if link is not None:
            self._read(link)

    def _handshake(self, sock: socket.socket, peer: tuple) -> WorkerLink | None:
        """Authenticate a new connection, take its hello and admit or reject it; the socket is
        shut down (which unblocks the reads) if that takes more than HANDSHAKE_TIMEOUT."""
        sock.setblocking(True)
        timer = threading.Timer(HANDSHAKE_TIMEOUT, shutdown_socket, (sock,))
        timer.start()
        conn = Connection(os.dup(sock.fileno()))
        try:
            deliver_challenge(conn, self.authkey)
            answer_challenge(conn, self.authkey)
            hello = protocol.receive(conn, (Hello,))
        except protocol.ProtocolError as exc:  # authenticated, but not a hello of ours
            logger.warning("worker connection from %s rejected: %s", peer[0], exc)
            _reply_and_close(conn, sock, Reject(f"expected a Hello: {exc}"))
            return None
        except Exception as exc:  # wrong key, garbage, timeout
            logger.warning("worker connection from %s refused: %s", peer[0], exc)
            conn.close()
            sock.close()
            return None
        finally:
            timer.cancel()
        link = WorkerLink(conn, sock, hello)
        refusal = self._admit(link, hello)
        if refusal is not None:
            logger.warning("worker rejected: %s", refusal.reason)
            link.send(refusal)
            link.close()
            return None
        return link

    def _read(self, link: WorkerLink) -> None:
        while True:
            try:
                message = protocol.receive(link.conn, protocol.WORKER_MESSAGES)
            except (EOFError, OSError) as exc:
                if not self._stopping.is_set():
                    self._lost(link, f"connection closed ({type(exc).__name__})")
                link.close()
                return
            except protocol.ProtocolError as exc:
                link.last_seen = time.monotonic()
                logger.warning("bench %s: ignoring a worker message: %s", link.bench, exc)
                continue
            link.last_seen = time.monotonic()
            if isinstance(message, Heartbeat):
                continue
            if isinstance(message, Started):
                link.t0[message.run_id] = message.t0
                continue
            try:
                self._deliver(link, message)
            except Exception:  # a bad message must not end the reader (nor the worker)
                logger.exception("bench %s: handling %s failed", link.bench,
                                 type(message).__name__)


def _reply_and_close(conn: Connection, sock: socket.socket,
                     message: protocol.ServerMessage) -> None:
    try:
        protocol.send(conn, message)
    except (OSError, ValueError):
        pass
    conn.close()
    sock.close()


def shutdown_socket(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
