"""The view process, and ``ViewProcess``: the controller's non-blocking handle on it.

The viser view runs in a process of its own (DESIGN.md §1: a browser connecting to a viser
server in the control loop's process stalled a 500 Hz loop by up to 26 ms). Two Unix socket
pairs, created by the controller and inherited by the child, connect them:

- **snapshots** (``SOCK_DGRAM``, controller → view): one datagram per snapshot, sent with
  ``MSG_DONTWAIT``, so ``publish`` never blocks. The kernel queue is bounded by the send
  buffer (``queue_bytes``). When it is full the view has fallen behind; ``publish`` then reads
  the *oldest* queued snapshot off the view's end (the controller keeps that end open for
  exactly this) and queues the new one: drop-oldest, O(1). Once per frame (``rate_hz``) the
  view drains the queue and draws only the newest snapshot; it never sleeps on this socket,
  so a send never has to wake it.
- **control** (``SOCK_SEQPACKET``, both ways, reliable and ordered): ``ViewSetup`` down (at
  start and on change); up, the GUI's ``ViewRequest``s, a ready notice with the bound port,
  and a status report (snapshots drawn, last tick) twice a second. The controller reads it
  with ``poll_requests`` (non-blocking; ``fileno`` suits ``loop.add_reader``). When the
  controller closes its end the view exits.

Upstream framing: one tag byte — ``R`` a request (``snapshot.encode_request`` JSON), ``Y``
ready (JSON ``{"port": …}``), ``S`` status (JSON ``{"drawn": …, "tick": …, "bad": …,
"robot": …}``).

Run by hand, ``python -m controller.view --port 8080 --host 127.0.0.1`` without descriptors
shows the device's robot at rest at the top of the default circle, marked "no controller",
and logs (and drops) GUI requests: a way to check the view and its proxy without a controller.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import queue
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType, TracebackType
from typing import TYPE_CHECKING, Any, Final

from controller.device import load_default_device, load_device
from controller.fpvc import DEFAULT_PARAMS
from controller.kinematics import forward, inverse
from controller.trajectory import DEFAULT_CIRCLE
from controller.view.loopback import check_loopback
from controller.view.snapshot import (
    VIEW_USER_HEADER,
    SnapshotDecoder,
    SnapshotEncoder,
    ViewProtocolError,
    ViewRequest,
    ViewSetup,
    ViewSnapshot,
    decode_request,
    decode_setup,
    encode_request,
    encode_setup,
    message_kind,
)

if TYPE_CHECKING:
    import viser

# viser is imported only inside the view process (scene, gui): the controller imports this
# module for ViewProcess and must not pay for, or be disturbed by, viser.

__all__ = [
    "DEFAULT_RATE_HZ",
    "SnapshotQueue",
    "ViewProcess",
    "ViewProcessError",
    "ViewStats",
    "check_loopback",
    "main",
    "run_view",
]

logger = logging.getLogger(__name__)

DEFAULT_RATE_HZ: Final = 30.0
"""Snapshots sent and drawn per second at most, by default. 60 Hz is allowed (DESIGN.md caps
the view at 60 Hz); 30 Hz roughly halves the view's CPU use (bench/bench_view.py), which on a
two-core machine it shares with the control loop, and moves the pedal ≤ 5 mm per frame."""

_MAX_DATAGRAM: Final = 65536
_TAG_REQUEST: Final = b"R"
_TAG_READY: Final = b"Y"
_TAG_STATUS: Final = b"S"
_STATUS_PERIOD_S: Final = 0.5
_SETUP_TIMEOUT_S: Final = 30.0
_REQUEST_SEND_TIMEOUT_S: Final = 1.0


class ViewProcessError(RuntimeError):
    """The view process could not be started, or died during start-up."""


@dataclass(slots=True)
class ViewStats:
    """Counters of the controller side of the view link (read them; ``ViewProcess`` writes).

    Fields:
        published: snapshots queued for the view.
        throttled: ``publish`` calls inside the rate limit (nothing sent).
        dropped_oldest: queued snapshots discarded to make room for a newer one.
        failed: snapshots not queued at all (no view, or an encoding error).
        bad_messages: upstream messages that could not be parsed.
        drawn: snapshots the view reports as drawn.
        drawn_tick: the tick of the last snapshot the view drew (None before the first).
        view_robot: the robot name of the setup the view shows (None before its first
            status report).
    """

    published: int = 0
    throttled: int = 0
    dropped_oldest: int = 0
    failed: int = 0
    bad_messages: int = 0
    drawn: int = 0
    drawn_tick: int | None = None
    view_robot: str | None = None


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    # The child imports ``controller`` from the same tree as this process.
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


class SnapshotQueue:
    """The controller → view snapshot path: a bounded, drop-oldest datagram queue.

    A ``SOCK_DGRAM`` socket pair: the controller sends on ``tx`` with ``MSG_DONTWAIT``; the view
    reads ``view_end`` (inherited by the child). The bound is the sender's buffer. When it is
    full, ``put`` reads the oldest datagram off ``view_end`` — this side keeps it open for that —
    and sends again, so the queue always holds the newest snapshots.

    Args:
        queue_bytes: SO_SNDBUF of the sending end, bytes (the kernel doubles it and charges
            ~1.3 kB per small datagram: 8192 holds about a dozen snapshots).
    """

    def __init__(self, queue_bytes: int = 8192) -> None:
        if queue_bytes < 1024:
            raise ValueError(f"queue_bytes must be ≥ 1024, got {queue_bytes}")
        self.tx, self.view_end = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.tx.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, queue_bytes)
        self.sent = 0
        self.dropped_oldest = 0
        self.failed = 0

    def put(self, data: bytes) -> bool:
        """Queue one datagram without blocking; drop the oldest queued one if full.

        Returns:
            True if queued; False on a socket error (e.g. closed), counted in ``failed``.
        """
        try:
            self.tx.send(data, socket.MSG_DONTWAIT)
        except BlockingIOError:
            with contextlib.suppress(BlockingIOError):
                # The view may have drained it meanwhile; then there is room anyway.
                self.view_end.recv(_MAX_DATAGRAM, socket.MSG_DONTWAIT)
                self.dropped_oldest += 1
            try:
                self.tx.send(data, socket.MSG_DONTWAIT)
            except OSError:
                self.failed += 1
                return False
        except OSError:
            self.failed += 1
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        """Close both ends (the child keeps its own inherited copy of ``view_end``)."""
        self.tx.close()
        self.view_end.close()


class ViewProcess:
    """Starts the view process and exchanges snapshots and requests with it, never blocking.

    Args:
        setup: the robot to show.
        host: loopback address for viser to bind.
        port: TCP port for viser; 0 picks a free one. viser takes the next free port when the
            one asked for is busy, so read ``port`` after ``start``.
        rate_hz: the most snapshots per second sent (and drawn).
        queue_bytes: the snapshot queue's send buffer, bytes (the kernel doubles it and counts
            ~1.3 kB per small datagram; 8192 holds about a dozen snapshots).
        python: the interpreter that runs the view.

    ``start`` blocks until the view listens (call it before the control loop runs); the other
    methods are O(1), non-blocking and never raise into the caller. In the loop: build a
    snapshot only when ``due()`` (most ticks are inside the rate limit), ``publish`` it, and
    drain ``poll_requests()`` every tick or from ``loop.add_reader(view.fileno(), …)``::

        view = ViewProcess(ViewSetup.from_device(device, hip_mm=profile.hip_mm))
        view.start()
        ...                                    # every tick:
        if view.due():
            view.publish(ViewSnapshot(...))
        for request in view.poll_requests():
            ...                                # act on SetParams, EStop, …
        ...
        view.stop()
    """

    def __init__(
        self,
        setup: ViewSetup,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        rate_hz: float = DEFAULT_RATE_HZ,
        queue_bytes: int = 8192,
        python: str = sys.executable,
    ) -> None:
        check_loopback(host)
        if not 0 <= port <= 65535:
            raise ValueError(f"port must be within 0–65535, got {port}")
        if not (math.isfinite(rate_hz) and 0.0 < rate_hz <= 1000.0):
            raise ValueError(f"rate_hz must be within (0, 1000], got {rate_hz}")
        if queue_bytes < 1024:
            raise ValueError(f"queue_bytes must be ≥ 1024, got {queue_bytes}")
        self._setup = setup
        self._host = host
        self._requested_port = port
        self._period_s = 1.0 / rate_hz
        self._rate_hz = rate_hz
        self._queue_bytes = queue_bytes
        self._python = python
        self._encoder = SnapshotEncoder()
        self._next_due_s = -math.inf
        self._child: subprocess.Popen[bytes] | None = None
        self._snapshots: SnapshotQueue | None = None
        self._ctl: socket.socket | None = None
        self._pending_setup: bytes | None = None
        self._link_closed = False
        self._warned: set[str] = set()
        self.port: int | None = None
        """The TCP port viser listens on (None until the view is ready)."""
        self.stats = ViewStats()

    # -- lifecycle -----------------------------------------------------------------------------

    def start(self, timeout_s: float = 30.0) -> int:
        """Start the view process and wait until it listens.

        Args:
            timeout_s: how long to wait for the view to report ready, s.

        Returns:
            The TCP port viser listens on.

        Raises:
            ViewProcessError: already running, the child exited, or it was not ready in time.
        """
        if self._child is not None:
            raise ViewProcessError("the view process is already running")
        snapshots = SnapshotQueue(self._queue_bytes)
        snap_rx = snapshots.view_end
        ctl, ctl_child = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        command = [
            self._python,
            "-m",
            "controller.view",
            "--host",
            self._host,
            "--port",
            str(self._requested_port),
            "--rate-hz",
            repr(self._rate_hz),
            "--snapshot-fd",
            str(snap_rx.fileno()),
            "--control-fd",
            str(ctl_child.fileno()),
        ]
        try:
            child = subprocess.Popen(
                command,
                pass_fds=(snap_rx.fileno(), ctl_child.fileno()),
                stdin=subprocess.DEVNULL,
                # viser prints banners on stdout; the view logs on stderr.
                stdout=subprocess.DEVNULL,
                env=_child_env(),
            )
        except OSError as exc:
            snapshots.close()
            ctl.close()
            ctl_child.close()
            raise ViewProcessError(f"cannot start the view process: {exc}") from exc
        ctl_child.close()
        self._child = child
        self._snapshots, self._ctl = snapshots, ctl
        self._link_closed = False
        self.port = None
        self.stats = ViewStats()
        self._next_due_s = -math.inf
        try:
            ctl.settimeout(timeout_s)
            ctl.sendall(encode_setup(self._setup))
            self._wait_ready(timeout_s)
        except ViewProcessError:
            self.stop()
            raise
        except OSError as exc:
            # Most likely the child is already gone (a broken pipe); say so if it is.
            try:
                status: int | None = child.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                status = None
            self.stop()
            if status is not None:
                raise ViewProcessError(
                    f"the view process exited with status {status} during start-up"
                ) from exc
            raise ViewProcessError(f"view process link failed during start-up: {exc}") from exc
        ctl.setblocking(False)
        logger.info("view process %d serves http://%s:%d", child.pid, self._host, self.port)
        if self._requested_port not in (0, self.port):
            logger.warning("view port %d was busy; viser took %d", self._requested_port, self.port)
        assert self.port is not None
        return self.port

    def _wait_ready(self, timeout_s: float) -> None:
        assert self._ctl is not None and self._child is not None
        deadline = time.monotonic() + timeout_s
        while self.port is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                raise ViewProcessError(f"the view process was not ready within {timeout_s:g} s")
            readable, _, _ = select.select([self._ctl], [], [], min(remaining, 0.2))
            if not readable:
                if self._child.poll() is not None:
                    raise ViewProcessError(
                        f"the view process exited with status {self._child.returncode} "
                        "during start-up (see its log above)"
                    )
                continue
            data = self._ctl.recv(_MAX_DATAGRAM)
            if not data:
                status = self._child.wait(timeout=5.0)
                raise ViewProcessError(
                    f"the view process exited with status {status} during start-up"
                )
            self._handle_upstream(data, [])

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close the link (the view exits on it), wait, and terminate it if it lingers."""
        if self._ctl is not None:
            self._ctl.close()
        if self._snapshots is not None:
            self._snapshots.close()
        self._ctl = None
        self._snapshots = None
        child = self._child
        self._child = None
        if child is None:
            return
        try:
            child.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            logger.warning("view process %d did not exit; terminating it", child.pid)
            child.terminate()
            try:
                child.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()

    def __enter__(self) -> ViewProcess:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    @property
    def alive(self) -> bool:
        """True while the view process runs and its link is open."""
        return self._child is not None and self._child.poll() is None and not self._link_closed

    @property
    def pid(self) -> int | None:
        """The view process's id, or None when it is not running."""
        return None if self._child is None else self._child.pid

    def fileno(self) -> int:
        """The control socket (readable when requests wait), for ``loop.add_reader``; −1 when
        not running."""
        return -1 if self._ctl is None else self._ctl.fileno()

    # -- the control loop's side (O(1), non-blocking) -----------------------------------------

    def due(self) -> bool:
        """True when ``publish`` would send (the rate limit allows one more snapshot now)."""
        return time.monotonic() >= self._next_due_s

    def publish(self, snapshot: ViewSnapshot) -> bool:
        """Queue a snapshot for the view, dropping the oldest queued one if the queue is full.

        Args:
            snapshot: the state to show.

        Returns:
            True if queued; False if rate-limited, not running, or not encodable (counted in
            ``stats``; never raises, never blocks).
        """
        now = time.monotonic()
        if now < self._next_due_s:
            self.stats.throttled += 1
            return False
        snapshots = self._snapshots
        if snapshots is None or self._link_closed:
            self.stats.failed += 1
            return False
        try:
            data = self._encoder.encode(snapshot)
        except ViewProtocolError as exc:
            self.stats.failed += 1
            self._warn_once("encode", "snapshot not sent to the view: %s", exc)
            return False
        self._next_due_s = now + self._period_s
        if self._pending_setup is not None:
            self._flush_setup()
        dropped = snapshots.dropped_oldest
        queued = snapshots.put(data)
        self.stats.dropped_oldest += snapshots.dropped_oldest - dropped
        if not queued:
            self.stats.failed += 1
            self._warn_once("send", "snapshot not sent to the view (link closed)")
            return False
        self.stats.published += 1
        return True

    def set_setup(self, setup: ViewSetup) -> None:
        """Show another robot setup (sent now, or with the next ``publish``/``poll_requests``
        if the link is momentarily full)."""
        self._setup = setup
        self._pending_setup = encode_setup(setup)
        self._flush_setup()

    def _flush_setup(self) -> None:
        ctl = self._ctl
        if ctl is None or self._pending_setup is None:
            return
        try:
            ctl.send(self._pending_setup, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return
        except OSError as exc:
            self._warn_once("setup", "setup not sent to the view: %s", exc)
        self._pending_setup = None

    def poll_requests(self, max_count: int = 32) -> list[ViewRequest]:
        """The GUI requests waiting on the link, oldest first (non-blocking).

        Also takes in the view's ready and status reports (``port``, ``stats.drawn``…).
        Malformed messages are counted in ``stats.bad_messages``, logged, and skipped.

        Args:
            max_count: the most requests returned by one call.

        Returns:
            Up to ``max_count`` requests; empty when none wait or the view is not running.
        """
        requests: list[ViewRequest] = []
        ctl = self._ctl
        if ctl is None:
            return requests
        if self._pending_setup is not None:
            self._flush_setup()
        while len(requests) < max_count:
            try:
                data = ctl.recv(_MAX_DATAGRAM, socket.MSG_DONTWAIT)
            except BlockingIOError:
                break
            except OSError as exc:
                self._link_lost(f"view link error: {exc}")
                break
            if not data:
                self._link_lost("the view process closed its link")
                break
            self._handle_upstream(data, requests)
        return requests

    def _link_lost(self, why: str) -> None:
        if not self._link_closed:
            logger.warning("%s; snapshots go nowhere until the view is restarted", why)
        self._link_closed = True

    def _handle_upstream(self, data: bytes, requests: list[ViewRequest]) -> None:
        tag, body = data[:1], data[1:]
        try:
            if tag == _TAG_REQUEST:
                requests.append(decode_request(body))
            elif tag == _TAG_STATUS:
                status = json.loads(body)
                self.stats.drawn = int(status["drawn"])
                tick = status["tick"]
                self.stats.drawn_tick = None if tick is None else int(tick)
                self.stats.view_robot = str(status["robot"])
            elif tag == _TAG_READY:
                port = int(json.loads(body)["port"])
                if not 0 < port <= 65535:
                    raise ValueError(f"port {port} out of range")
                self.port = port
            else:
                raise ValueError(f"unknown message tag {tag!r}")
        except (ValueError, KeyError, TypeError) as exc:
            self.stats.bad_messages += 1
            logger.warning("bad message from the view process: %s", exc)

    def _warn_once(self, key: str, message: str, *args: object) -> None:
        if key not in self._warned:
            self._warned.add(key)
            logger.warning(message, *args)


# --- the view process ------------------------------------------------------------------------


class _Link:
    """The view's end of the control socket: forwards requests and reports upstream."""

    def __init__(self, ctl: socket.socket | None) -> None:
        self._ctl = ctl
        if ctl is not None:
            ctl.settimeout(_REQUEST_SEND_TIMEOUT_S)

    def send(self, tag: bytes, body: bytes) -> None:
        """Send a request or the ready notice, waiting up to a second for room."""
        if self._ctl is None:
            return
        try:
            self._ctl.send(tag + body)
        except TimeoutError:
            logger.error("the controller is not reading the view link; a message was lost")
        except OSError as exc:
            logger.error("view link send failed: %s", exc)

    def report(self, tag: bytes, body: bytes) -> None:
        """Send a status report if there is room now (a newer one follows anyway)."""
        if self._ctl is None:
            return
        try:
            self._ctl.send(tag + body, socket.MSG_DONTWAIT)
        except BlockingIOError:
            pass
        except OSError as exc:
            logger.debug("view status not sent: %s", exc)


class ClientUsers:
    """Which signed-in user each viser client is, from the proxy's handshake header
    (``VIEW_USER_HEADER``); any thread may ask."""

    def __init__(self, server: viser.ViserServer) -> None:
        # viser 1.1 keeps each client's websockets connection (with its handshake request) in
        # its private websocket server, whose connect callbacks run at the handshake (the
        # public ones only after the first camera message); tests/backend/test_viser_proxy.py
        # covers this against the pinned viser.
        self._infra: Any = server._websock_server
        self._users: dict[int, str] = {}
        self._lock = threading.Lock()
        self._infra.on_client_connect(self._connected)
        self._infra.on_client_disconnect(self._disconnected)

    def _connected(self, client: Any) -> None:
        connection = self._infra._live_connections.get(client.client_id)
        request = getattr(connection, "request", None)
        user = None if request is None else request.headers.get(VIEW_USER_HEADER)
        if user:
            with self._lock:
                self._users[client.client_id] = user[:64]
            logger.info("view client %s is %s", client.client_id, user[:64])
        else:
            logger.warning("view client %s came without the proxy: its requests are anonymous",
                           client.client_id)  # fmt: skip

    def _disconnected(self, client: Any) -> None:
        with self._lock:
            self._users.pop(client.client_id, None)

    def get(self, client_id: int) -> str | None:
        """The username of the client, None if it did not come through the proxy."""
        with self._lock:
            return self._users.get(client_id)

    def snapshot(self) -> dict[int, str]:
        """Every connected client's username, by client id."""
        with self._lock:
            return dict(self._users)


class _Session:
    """The scene, the panel and the request queue for one setup."""

    def __init__(
        self,
        server: viser.ViserServer,
        setup: ViewSetup,
        wake: socket.socket,
        users: ClientUsers | None = None,
    ) -> None:
        # viser-importing modules load in the view process only (see the module docstring).
        from controller.view.gui import ControlPanel  # noqa: PLC0415
        from controller.view.scene import RobotScene  # noqa: PLC0415

        self.requests: queue.SimpleQueue[ViewRequest] = queue.SimpleQueue()
        self._wake = wake
        self.scene = RobotScene(server, setup)
        self.panel = ControlPanel(
            server, setup, self.submit, identify=None if users is None else users.get
        )

    def submit(self, request: ViewRequest) -> None:
        """Enqueue a GUI request and wake the main loop (any thread; never blocks)."""
        self.requests.put(request)
        with contextlib.suppress(BlockingIOError):
            self._wake.send(b"\0")

    def close(self) -> None:
        self.scene.remove()
        self.scene.server.gui.reset()


def run_view(
    snapshots: socket.socket | None,
    control: socket.socket | None,
    host: str,
    port: int,
    *,
    rate_hz: float = DEFAULT_RATE_HZ,
    setup: ViewSetup | None = None,
    initial: ViewSnapshot | None = None,
) -> int:
    """The view process's main loop: draw the newest snapshot at ≤ rate_hz, forward requests.

    Args:
        snapshots: the snapshot datagram socket (None: nothing to read).
        control: the control socket to the controller (None: standalone, requests are logged
            and dropped).
        host: loopback address for viser.
        port: TCP port for viser (0: any free one).
        rate_hz: the most draws per second.
        setup: the robot, when there is no control socket to receive it from.
        initial: a snapshot to draw before any arrives.

    Returns:
        Process exit status: 0 when the controller closed the link or on SIGTERM/SIGINT, 2 when
        no valid setup arrived.
    """
    from controller.view.scene import make_server  # noqa: PLC0415  (viser: view process only)

    link = _Link(control)
    if setup is None:
        if control is None:
            raise ValueError("run_view needs a setup or a control socket to receive one")
        setup = _receive_setup(control)
        if setup is None:
            return 2
    stopping = False
    wake_rx, wake_tx = socket.socketpair()
    wake_rx.setblocking(False)
    wake_tx.setblocking(False)

    def on_signal(signum: int, frame: FrameType | None) -> None:
        nonlocal stopping
        stopping = True
        with contextlib.suppress(OSError):
            wake_tx.send(b"\0")

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    server = make_server(host, port, label=f"HE-LRR — {setup.robot_name}")
    users = ClientUsers(server)
    session = _Session(server, setup, wake_tx, users)
    decoder = SnapshotDecoder()
    link.send(_TAG_READY, json.dumps({"port": server.get_port()}).encode())
    logger.info("view of %s on http://%s:%d", setup.robot_name, host, server.get_port())
    period_s = 1.0 / rate_hz
    pending: ViewSnapshot | None = initial
    last_drawn: ViewSnapshot | None = None
    next_status_s = 0.0
    drawn = 0
    drawn_tick: int | None = None
    bad = 0
    failed_draws = 0
    # The loop sleeps on the control socket and the waker only, and reads the snapshot socket
    # once per frame: nothing ever waits on the snapshot socket, so the controller's send never
    # has to wake this process (a wake-up per publish cost the sender ≈ 10 µs more at the median
    # and handed its core to the view, bench/bench_view.py).
    sources = [s for s in (control, wake_rx) if s is not None]
    next_frame_s = time.monotonic()
    try:
        while not stopping:
            timeout = max(0.0, next_frame_s - time.monotonic())
            readable, _, _ = select.select(sources, [], [], timeout)
            if wake_rx in readable:
                with contextlib.suppress(BlockingIOError):
                    while wake_rx.recv(4096):
                        pass
            if control is not None and control in readable:
                try:
                    data = control.recv(_MAX_DATAGRAM)
                except OSError as exc:
                    logger.info("the view link failed (%s); exiting", exc)
                    break
                if not data:
                    logger.info("the controller closed the view link; exiting")
                    break
                new_setup = _parse_setup(data)
                if new_setup is not None and new_setup != setup:
                    session.close()
                    setup = new_setup
                    session = _Session(server, setup, wake_tx, users)
                    drawn_tick = None
                    pending = pending or last_drawn
            while not session.requests.empty():
                request = session.requests.get_nowait()
                if control is None:
                    logger.info("no controller connected: %s dropped", request.kind)
                else:
                    link.send(_TAG_REQUEST, encode_request(request))
            now = time.monotonic()
            if now < next_frame_s:
                continue
            next_frame_s = max(next_frame_s + period_s, now)
            latest = _newest(snapshots)
            if latest is not None:
                try:
                    pending = decoder.decode(latest)
                except ViewProtocolError as exc:
                    bad += 1
                    if bad == 1 or bad % 1000 == 0:
                        logger.warning("bad snapshot (%d so far): %s", bad, exc)
            if pending is not None:
                try:
                    session.scene.draw(pending, now)
                    session.panel.sync(pending)
                except Exception:
                    # A drawing bug must not take the view (and its e-stop button) away.
                    failed_draws += 1
                    if failed_draws == 1 or failed_draws % 1000 == 0:
                        logger.exception("drawing snapshot %d failed", pending.tick)
                else:
                    drawn += 1
                    drawn_tick = pending.tick
                    last_drawn = pending
                pending = None
            if now >= next_status_s:
                next_status_s = now + _STATUS_PERIOD_S
                status = {
                    "drawn": drawn,
                    "tick": drawn_tick,
                    "bad": bad,
                    "robot": setup.robot_name,
                }
                link.report(_TAG_STATUS, json.dumps(status).encode())
    finally:
        server.stop()
        wake_rx.close()
        wake_tx.close()
    return 0


def _newest(snapshots: socket.socket | None) -> bytes | None:
    """Drain the snapshot socket; the newest datagram (older ones are stale already)."""
    newest = None
    if snapshots is not None:
        with contextlib.suppress(BlockingIOError):
            while True:
                newest = snapshots.recv(_MAX_DATAGRAM, socket.MSG_DONTWAIT)
    return newest


def _parse_setup(data: bytes) -> ViewSetup | None:
    try:
        if message_kind(data) != "setup":
            raise ViewProtocolError("expected a setup message on the control link")
        return decode_setup(data)
    except ViewProtocolError as exc:
        logger.error("%s", exc)
        return None


def _receive_setup(control: socket.socket) -> ViewSetup | None:
    readable, _, _ = select.select([control], [], [], _SETUP_TIMEOUT_S)
    if not readable:
        logger.error("no setup from the controller within %g s", _SETUP_TIMEOUT_S)
        return None
    data = control.recv(_MAX_DATAGRAM)
    if not data:
        logger.error("the controller closed the view link before sending a setup")
        return None
    return _parse_setup(data)


def _standalone(device_path: Path | None) -> tuple[ViewSetup, ViewSnapshot]:
    """The device's robot at rest at the top of the default circle, with no controller."""
    device = load_default_device() if device_path is None else load_device(device_path)
    setup = ViewSetup.from_device(device)
    lengths = inverse(DEFAULT_CIRCLE.point_at(0.25), device.geometry)
    pedal = forward(lengths, device.geometry)
    snapshot = ViewSnapshot(
        tick=0,
        t_s=0.0,
        state="no controller",
        phase="",
        mode="motomed",
        direction="ccw",
        lengths_mm=lengths,
        pedal_mm=pedal,
        mcf_raw_n=math.nan,
        mcf_filtered_n=math.nan,
        error_mm=DEFAULT_CIRCLE.signed_error(pedal),
        speed_mm_s=0.0,
        v_t_mm_s=0.0,
        path_phase=DEFAULT_CIRCLE.phase(pedal),
        cycles=0,
        flags=0,
        trajectory=DEFAULT_CIRCLE,
        params=DEFAULT_PARAMS,
    )
    return setup, snapshot


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m controller.view``."""
    parser = argparse.ArgumentParser(
        prog="python -m controller.view",
        description="The HE-LRR 3-D view (viser), fed by the controller over inherited sockets.",
    )
    parser.add_argument("--host", default="127.0.0.1", help="loopback address to bind")
    parser.add_argument("--port", type=int, default=8080, help="TCP port (0: any free one)")
    parser.add_argument(
        "--rate-hz", type=float, default=DEFAULT_RATE_HZ, help="most draws per second"
    )
    parser.add_argument("--snapshot-fd", type=int, help="inherited snapshot datagram socket")
    parser.add_argument("--control-fd", type=int, help="inherited control socket")
    parser.add_argument(
        "--device", type=Path, help="device file for the standalone view (no descriptors)"
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the view process; bad arguments print one line and exit 2."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        check_loopback(args.host)
        if not 0 <= args.port <= 65535:
            raise ValueError(f"--port must be within 0–65535, got {args.port}")
        if not (math.isfinite(args.rate_hz) and 0.0 < args.rate_hz <= 1000.0):
            raise ValueError(f"--rate-hz must be within (0, 1000], got {args.rate_hz}")
        if (args.snapshot_fd is None) != (args.control_fd is None):
            raise ValueError("--snapshot-fd and --control-fd go together")
        if args.snapshot_fd is None:
            setup, snapshot = _standalone(args.device)
            return run_view(
                None,
                None,
                args.host,
                args.port,
                rate_hz=args.rate_hz,
                setup=setup,
                initial=snapshot,
            )
        snapshots = socket.socket(fileno=args.snapshot_fd)
        control = socket.socket(fileno=args.control_fd)
    except (ValueError, OSError) as exc:
        print(f"controller.view: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    return run_view(snapshots, control, args.host, args.port, rate_hz=args.rate_hz)
