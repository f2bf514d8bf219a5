"""Bench the view link: what ``ViewProcess.publish`` costs the control loop, and what the view
process can draw.

    .venv/bin/python bench/bench_view.py [--calls 20000] [--ticks 3000] [--seconds 5]

Part 1 (controller side) prints the snapshot's size and the cost of building and encoding one
(back to back, hot caches); then, in a 500 Hz loop (2 ms sleep per tick, ``--ticks`` ticks)
with the real view process running at its default 60 Hz, p50/p99/max µs per
``ViewProcess.publish`` call that was throttled (most ticks) and that sent (encode + one
datagram), then the same with the view SIGSTOPped (each send also drops the oldest queued
snapshot). For scale it prints what a bare ``time.monotonic()`` costs after the same sleep.

Part 2 (view side) publishes as fast as the link takes for ``--seconds`` with the view's draw
rate unlimited (1000 Hz), and prints snapshots sent and drawn per second; then at 30 and 60 Hz
it prints the view process's CPU use with no browser and with one minimal browser (a websocket
client that reads every frame viser sends).
"""

from __future__ import annotations

import argparse
import os
import signal
import threading
import time
from collections.abc import Callable

import msgspec.msgpack
import viser
from websockets.sync.client import connect
from websockets.typing import Subprotocol

from controller.device import load_default_device
from controller.fpvc import DEFAULT_PARAMS
from controller.kinematics import forward, inverse
from controller.trajectory import DEFAULT_CIRCLE
from controller.view.process import ViewProcess
from controller.view.snapshot import SnapshotEncoder, ViewSetup, ViewSnapshot

DEVICE = load_default_device()
LENGTHS = [inverse(DEFAULT_CIRCLE.point_at(k / 360.0), DEVICE.geometry) for k in range(360)]


def make_snapshot(tick: int) -> ViewSnapshot:
    lengths = LENGTHS[tick % 360]
    return ViewSnapshot(
        tick=tick,
        t_s=tick * 0.002,
        state="running",
        phase="active",
        mode="motomed",
        direction="ccw",
        lengths_mm=lengths,
        pedal_mm=forward(lengths, DEVICE.geometry),
        mcf_raw_n=25.0,
        mcf_filtered_n=24.0,
        error_mm=0.5,
        speed_mm_s=80.0,
        v_t_mm_s=80.0,
        path_phase=(tick % 360) / 360.0,
        cycles=tick // 360,
        flags=0,
        trajectory=DEFAULT_CIRCLE,
        params=DEFAULT_PARAMS,
    )


def percentiles_us(samples_ns: list[int]) -> str:
    ordered = sorted(samples_ns)
    p50 = ordered[len(ordered) // 2] / 1000.0
    p99 = ordered[min(len(ordered) - 1, int(len(ordered) * 0.99))] / 1000.0
    return f"p50 {p50:6.2f} µs   p99 {p99:6.2f} µs   max {ordered[-1] / 1000.0:7.1f} µs"


def time_calls(fn: Callable[[], object], calls: int) -> list[int]:
    samples = []
    for _ in range(calls):
        start = time.perf_counter_ns()
        fn()
        samples.append(time.perf_counter_ns() - start)
    return samples


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as stat:
        fields = stat.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def tick_loop(view: ViewProcess, ticks: int, period_s: float) -> tuple[list[int], list[int]]:
    """A control loop's use of the view: every tick publish (rate-limited) and poll.

    Returns the ns per ``publish`` call that sent, and per call that was throttled.
    """
    sent: list[int] = []
    throttled: list[int] = []
    for tick in range(ticks):
        time.sleep(period_s)
        snapshot = make_snapshot(tick)
        start = time.perf_counter_ns()
        queued = view.publish(snapshot)
        elapsed = time.perf_counter_ns() - start
        (sent if queued else throttled).append(elapsed)
        view.poll_requests()
    return sent, throttled


def controller_side(calls: int, ticks: int) -> None:
    setup = ViewSetup.from_device(DEVICE)
    snapshot = make_snapshot(1)
    encoder = SnapshotEncoder()
    data = encoder.encode(snapshot)
    print(f"snapshot datagram: {len(data)} bytes")
    build = time_calls(lambda: make_snapshot(7), calls)
    print(f"build ViewSnapshot (hot)      {percentiles_us(build)}")
    encode = time_calls(lambda: encoder.encode(snapshot), calls)
    print(f"encode, cached tail (hot)     {percentiles_us(encode)}")

    # Code that runs once per tick after a sleep finds cold caches; this is the floor.
    baseline = []
    for _ in range(ticks):
        time.sleep(0.002)
        start = time.perf_counter_ns()
        time.monotonic()
        baseline.append(time.perf_counter_ns() - start)
    print(f"baseline: monotonic() after a 2 ms sleep   {percentiles_us(baseline)}")

    view = ViewProcess(setup, port=0)
    view.start()
    try:
        sent, throttled = tick_loop(view, ticks, 0.002)
        print(f"500 Hz loop, publish throttled   {percentiles_us(throttled)}  ({len(throttled)})")
        print(f"500 Hz loop, publish sent        {percentiles_us(sent)}  ({len(sent)})")
        assert view.pid is not None
        os.kill(view.pid, signal.SIGSTOP)
        try:
            dropped = view.stats.dropped_oldest
            sent, _ = tick_loop(view, ticks, 0.002)
            print(
                f"view stalled, publish sent      {percentiles_us(sent)}  ({len(sent)}, "
                f"{view.stats.dropped_oldest - dropped} oldest dropped)"
            )
        finally:
            os.kill(view.pid, signal.SIGCONT)
    finally:
        view.stop()


def _browser(port: int, stop: threading.Event, frames: list[int]) -> None:
    protocol = Subprotocol(f"viser-v{viser.__version__}")
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[protocol], open_timeout=10) as ws:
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
        while not stop.is_set():
            try:
                frame = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            frames[0] += 1
            frames[1] += len(frame)


def run_for(view: ViewProcess, seconds: float, tick0: int) -> int:
    tick = tick0
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if view.due():
            view.publish(make_snapshot(tick))
            tick += 1
        view.poll_requests()
        time.sleep(0.0005)
    return tick


def view_side(seconds: float) -> None:
    setup = ViewSetup.from_device(DEVICE)
    view = ViewProcess(setup, port=0, rate_hz=1000.0)
    view.start()
    try:
        time.sleep(0.5)
        start_drawn = view.stats.drawn
        start_published = view.stats.published
        started = time.monotonic()
        tick = 0
        while time.monotonic() - started < seconds:
            view.publish(make_snapshot(tick))
            tick += 1
            view.poll_requests()
        elapsed = time.monotonic() - started
        time.sleep(0.7)
        view.poll_requests()
        print(
            f"unlimited: sent {(view.stats.published - start_published) / elapsed:7.0f}/s, "
            f"drawn {(view.stats.drawn - start_drawn) / elapsed:6.0f}/s, "
            f"dropped oldest {view.stats.dropped_oldest}"
        )
    finally:
        view.stop()

    for rate_hz in (30.0, 60.0):
        cpu_load(setup, rate_hz, seconds)


def cpu_load(setup: ViewSetup, rate_hz: float, seconds: float) -> None:
    """The view process's CPU use while drawing at a rate, without and with a browser."""
    view = ViewProcess(setup, port=0, rate_hz=rate_hz)
    view.start()
    assert view.pid is not None and view.port is not None
    try:
        tick = run_for(view, 1.0, 0)
        cpu0, wall0 = cpu_seconds(view.pid), time.monotonic()
        tick = run_for(view, seconds, tick)
        cpu_alone = (cpu_seconds(view.pid) - cpu0) / (time.monotonic() - wall0)
        stop = threading.Event()
        frames = [0, 0]
        thread = threading.Thread(target=_browser, args=(view.port, stop, frames), daemon=True)
        thread.start()
        run_for(view, 1.0, tick)
        cpu0, wall0 = cpu_seconds(view.pid), time.monotonic()
        frames0 = list(frames)
        run_for(view, seconds, tick)
        wall = time.monotonic() - wall0
        cpu_browser = (cpu_seconds(view.pid) - cpu0) / wall
        stop.set()
        thread.join()
        print(
            f"at {rate_hz:.0f} Hz: view process CPU {100 * cpu_alone:5.1f} % of a core without a "
            f"browser, {100 * cpu_browser:5.1f} % with one "
            f"({(frames[1] - frames0[1]) / wall / 1024:.0f} KiB/s sent to it)"
        )
    finally:
        view.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=20000)
    parser.add_argument("--ticks", type=int, default=3000, help="ticks of the 500 Hz loop")
    parser.add_argument("--seconds", type=float, default=5.0)
    args = parser.parse_args()
    print(f"cores: {os.cpu_count()}, load average {os.getloadavg()[0]:.2f}")
    controller_side(args.calls, args.ticks)
    view_side(args.seconds)


if __name__ == "__main__":
    main()
