"""The view process, end to end: the real subprocess, its sockets, and a browser's websocket."""

from __future__ import annotations

import dataclasses
import os
import signal
import socket
import struct
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator

import msgspec.msgpack
import pytest
import viser
import zstandard
from websockets.sync.client import ClientConnection, connect
from websockets.typing import Subprotocol

from controller.device import load_default_device
from controller.fpvc import DEFAULT_PARAMS
from controller.kinematics import forward, inverse
from controller.trajectory import DEFAULT_CIRCLE
from controller.view.process import (
    SnapshotQueue,
    ViewProcess,
    ViewProcessError,
    check_loopback,
    main,
)
from controller.view.snapshot import (
    EStop,
    SetMode,
    ViewRequest,
    ViewSetup,
    ViewSnapshot,
    encode_request,
)

DEVICE = load_default_device()
SETUP = ViewSetup.from_device(DEVICE, hip_mm=(0.0, -1350.0, 500.0))
PROTOCOL = Subprotocol(f"viser-v{viser.__version__}")  # what viser's own page offers


def snapshot(tick: int) -> ViewSnapshot:
    point = DEFAULT_CIRCLE.point_at((tick % 100) / 100.0)
    lengths = inverse(point, DEVICE.geometry)
    return ViewSnapshot(
        tick=tick,
        t_s=tick * 0.002,
        state="running",
        phase="active",
        mode="motomed",
        direction="ccw",
        lengths_mm=lengths,
        pedal_mm=forward(lengths, DEVICE.geometry),
        mcf_raw_n=20.0,
        mcf_filtered_n=19.0,
        error_mm=0.0,
        speed_mm_s=60.0,
        v_t_mm_s=60.0,
        path_phase=(tick % 100) / 100.0,
        cycles=tick // 100,
        flags=0,
        trajectory=DEFAULT_CIRCLE,
        params=DEFAULT_PARAMS,
    )


def wait_for(
    condition: Callable[[], bool], view: ViewProcess, timeout_s: float = 15.0
) -> list[ViewRequest]:
    """Poll the link until a condition holds; the requests seen meanwhile."""
    seen: list[ViewRequest] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        seen += view.poll_requests()
        if condition():
            return seen
        time.sleep(0.02)
    raise AssertionError(f"condition not met within {timeout_s} s; stats {view.stats}")


@pytest.fixture(scope="module")
def view() -> Iterator[ViewProcess]:
    process = ViewProcess(SETUP, port=0, rate_hz=200.0)
    process.start()
    yield process
    process.stop()


# -- the snapshot queue alone ------------------------------------------------------------------


def test_snapshot_queue_is_bounded_and_keeps_the_newest() -> None:
    q = SnapshotQueue(8192)
    try:
        for i in range(300):
            assert q.put(struct.pack("<i", i) + bytes(400))
        got = []
        with pytest.raises(BlockingIOError):
            while True:
                got.append(struct.unpack_from("<i", q.view_end.recv(65536, socket.MSG_DONTWAIT))[0])
        assert 2 <= len(got) < 300
        assert got == list(range(300 - len(got), 300))  # the newest, in order
        assert q.dropped_oldest == 300 - len(got)
        assert q.sent == 300
        assert q.failed == 0
    finally:
        q.close()
    assert not q.put(b"after close")
    assert q.failed == 1


def test_snapshot_queue_refuses_a_tiny_buffer() -> None:
    with pytest.raises(ValueError, match="queue_bytes"):
        SnapshotQueue(100)


# -- the real view process ---------------------------------------------------------------------


def test_view_serves_its_page_on_loopback(view: ViewProcess) -> None:
    assert view.alive
    assert view.port is not None and view.port > 0
    with urllib.request.urlopen(f"http://127.0.0.1:{view.port}/", timeout=10) as response:
        assert response.status == 200
        assert b"<html" in response.read(4096).lower()


def test_published_snapshots_are_drawn(view: ViewProcess) -> None:
    for tick in range(1000, 1020):
        view.publish(snapshot(tick))
        time.sleep(0.006)
    last = 1019
    assert view.stats.published >= 1
    while not view.publish(snapshot(last + 1)):
        time.sleep(0.001)
    wait_for(lambda: view.stats.drawn_tick == last + 1, view)
    assert view.stats.drawn >= 1
    assert view.stats.view_robot == SETUP.robot_name
    assert view.stats.bad_messages == 0


def test_publish_is_rate_limited(view: ViewProcess) -> None:
    while not view.due():
        time.sleep(0.001)
    assert view.publish(snapshot(1))
    assert not view.due()
    throttled = view.stats.throttled
    assert not view.publish(snapshot(2))
    assert view.stats.throttled == throttled + 1


def test_a_stalled_view_loses_its_oldest_snapshots_not_the_loop(view: ViewProcess) -> None:
    assert view.pid is not None
    os.kill(view.pid, signal.SIGSTOP)  # our own child: the view stops reading
    try:
        dropped = view.stats.dropped_oldest
        for tick in range(5000, 5200):
            while not view.publish(snapshot(tick)):
                time.sleep(0.0005)
        assert view.stats.dropped_oldest > dropped
    finally:
        os.kill(view.pid, signal.SIGCONT)
    # The view wakes up to the newest snapshot, not to the ones queued when it stalled.
    wait_for(lambda: view.stats.drawn_tick == 5199, view)


def test_set_setup_redraws_another_robot(view: ViewProcess) -> None:
    view.set_setup(dataclasses.replace(SETUP, robot_name="HE-LRR bench B"))
    try:
        wait_for(lambda: view.stats.view_robot == "HE-LRR bench B", view)
    finally:
        view.set_setup(SETUP)
    wait_for(lambda: view.stats.view_robot == SETUP.robot_name, view)


def wait_for_request(
    view: ViewProcess, wanted: ViewRequest, timeout_s: float = 15.0
) -> list[ViewRequest]:
    seen: list[ViewRequest] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        seen += view.poll_requests()
        if wanted in seen:
            return seen
        time.sleep(0.02)
    raise AssertionError(f"{wanted!r} not received; got {seen}")


# A minimal browser: viser's wire format (zstd-compressed msgpack frames) over its websocket.


def _messages(frame: bytes) -> list[dict[str, object]]:
    size, compressed_size = struct.unpack_from("<QQ", frame)
    inner = zstandard.ZstdDecompressor().decompress(
        frame[16 : 16 + compressed_size], max_output_size=size
    )
    decoded = msgspec.msgpack.decode(inner)
    return list(decoded["messages"])


def _open_browser(port: int | None) -> ClientConnection:
    ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[PROTOCOL], open_timeout=10)
    # viser counts a client as connected once it reports its camera, as its page does.
    ws.send(
        msgspec.msgpack.encode(
            {
                "type": "ViewerCameraMessage",
                "wxyz": (1.0, 0.0, 0.0, 0.0),
                "position": (2.0, 0.0, 0.5),
                "fov": 1.0,
                "near": 0.01,
                "far": 100.0,
                "image_height": 480,
                "image_width": 640,
                "look_at": (0.0, -0.45, 0.35),
                "up_direction": (0.0, 0.0, 1.0),
            }
        )
    )
    return ws


def _find_gui(ws: ClientConnection, label: str, kind: str, timeout_s: float = 15.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        frame = ws.recv(timeout=timeout_s)
        assert isinstance(frame, bytes)
        for message in _messages(frame):
            props = message.get("props")
            if (
                message.get("type") == kind
                and isinstance(props, dict)
                and props.get("label") == label
            ):
                return str(message["uuid"])
    raise AssertionError(f"no {kind} labelled {label!r}")


def _update(ws: ClientConnection, uuid: str, value: object) -> None:
    ws.send(
        msgspec.msgpack.encode(
            {"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}}
        )
    )


def test_a_browser_click_reaches_the_controller_as_a_request(view: ViewProcess) -> None:
    with _open_browser(view.port) as ws:
        estop = _find_gui(ws, "EMERGENCY STOP", "GuiButtonMessage")
        _update(ws, estop, True)
        seen = wait_for_request(view, EStop())
        assert seen.count(EStop()) == 1


def test_a_browser_mode_change_reaches_the_controller(view: ViewProcess) -> None:
    with _open_browser(view.port) as ws:
        mode = _find_gui(ws, "Mode", "GuiDropdownMessage")
        _update(ws, mode, "cpm")
        wait_for_request(view, SetMode(mode="cpm"))


def test_malformed_upstream_messages_are_counted_not_raised() -> None:
    process = ViewProcess(SETUP, port=0)
    requests: list[ViewRequest] = []
    process._handle_upstream(b"Z{}", requests)
    process._handle_upstream(b'R{"kind":"reset"}', requests)
    process._handle_upstream(b'S{"drawn":1}', requests)
    process._handle_upstream(b'Y{"port":0}', requests)
    process._handle_upstream(b"R" + encode_request(EStop()), requests)
    assert requests == [EStop()]
    assert process.stats.bad_messages == 4


def test_not_started_is_harmless() -> None:
    process = ViewProcess(SETUP, port=0)
    assert not process.alive
    assert process.fileno() == -1
    assert not process.publish(snapshot(1))
    assert process.poll_requests() == []
    process.stop()


@pytest.mark.slow  # a process of its own (≈ 1.5–3 s)
def test_stop_ends_the_child_cleanly() -> None:
    process = ViewProcess(SETUP, port=0)
    process.start()
    child = process._child
    assert child is not None
    process.stop()
    assert child.returncode == 0
    assert not process.alive


def test_a_child_that_dies_at_start_is_reported() -> None:
    process = ViewProcess(SETUP, port=0, python=sys.executable)
    process._python = "/bin/false"
    with pytest.raises(ViewProcessError, match="exited"):
        process.start(timeout_s=10.0)
    assert not process.alive


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="loopback"):
        ViewProcess(SETUP, host="0.0.0.0")
    with pytest.raises(ValueError, match="port"):
        ViewProcess(SETUP, port=-1)
    with pytest.raises(ValueError, match="rate_hz"):
        ViewProcess(SETUP, rate_hz=0.0)
    with pytest.raises(ValueError, match="loopback"):
        check_loopback("10.0.0.1")


def test_the_command_line_refuses_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--host", "0.0.0.0"]) == 2
    assert "loopback" in capsys.readouterr().err
    assert main(["--snapshot-fd", "3"]) == 2
    assert "together" in capsys.readouterr().err
    assert main(["--rate-hz", "0"]) == 2
    assert "--rate-hz" in capsys.readouterr().err


@pytest.mark.slow  # a process of its own (≈ 1.5–3 s)
def test_standalone_view_serves_a_preview_and_stops_on_sigterm() -> None:
    import re
    import subprocess

    child = subprocess.Popen(
        [sys.executable, "-m", "controller.view", "--host", "127.0.0.1", "--port", "0"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stderr is not None
        port = None
        deadline = time.monotonic() + 30.0
        while port is None and time.monotonic() < deadline:
            line = child.stderr.readline()
            if not line:
                break
            found = re.search(r"view of .* on http://127\.0\.0\.1:(\d+)", line)
            if found:
                port = int(found.group(1))
        assert port is not None, "the standalone view never reported its port"
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as response:
            assert response.status == 200
        child.send_signal(signal.SIGTERM)
        assert child.wait(timeout=15) == 0
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        if child.stderr is not None:
            child.stderr.close()
