"""Modbus TCP: the cost of one control cycle (``read()`` then ``command()``), and a whole
session through the driver at the control rate with the default safety thresholds.

The driver is pipelined (``controller.robot.modbus``): ``read()`` takes the answer to the read
the previous call sent and ``command()`` does not wait for its answer, so a cycle costs CPU
time, not a round trip; back to back, each ``read()`` waits for the answer of the read sent by
the cycle before (one round trip per cycle, overlapped with the command's).

Starts the device simulator (``python -m controller.robot.device_sim``) in its own process on a
free loopback port, unless ``--port`` names a device that is already running, then times N
cycles of the driver (``ModbusRobot``): the state read (function code 04, 30 words) and the
velocity command with its heartbeat (function code 16, 7 words), back to back as fast as they
go, and again paced at the control period. Prints percentiles in µs, and the CPU time both
processes spend per cycle (a figure that, unlike the latencies, does not depend much on what
else the machine is doing).

The paced loop uses ``read()`` as the control loop does (pipelined) and also prints the age of
the state it returns.

``--session S`` instead runs a MOTomed session of S seconds through ``ControlLoop`` on the
controller's clock (``RealClock``, real-time set-up where granted) at ``--period-ms`` with the
default safety thresholds, against the simulator's patient, and prints how it ended, tick
lateness and state age percentiles, overruns, reads that had to wait, late answers.

    .venv/bin/python bench/bench_modbus.py [--cycles N] [--period-ms T] [--host H --port P]
    .venv/bin/python bench/bench_modbus.py --session 20 [--period-ms 2] [--no-realtime]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from controller.clock import RealClock
from controller.device import load_default_device
from controller.kinematics import Vec3
from controller.loop import ControlLoop, run_session
from controller.realtime import TickGc, prepare_realtime
from controller.robot.base import RobotState
from controller.robot.modbus import ModbusRobot
from controller.session import SessionSpec


def start_simulator(directory: Path, *extra: str) -> tuple[subprocess.Popen[bytes], int]:
    port_file = directory / "port"
    process = subprocess.Popen(
        [sys.executable, "-m", "controller.robot.device_sim", "--port", "0",
         "--port-file", str(port_file), *extra],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    deadline = time.monotonic() + 30.0
    while not port_file.exists():
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            raise SystemExit("the device simulator did not start")
        time.sleep(0.02)
    return process, int(port_file.read_text(encoding="utf-8"))


def process_cpu_s(pid: int | None) -> float:
    """User + system CPU time of process ``pid`` (None: this process), s (Linux /proc)."""
    if pid is None:
        return time.process_time()
    fields = Path(f"/proc/{pid}/stat").read_text(encoding="utf-8").rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def percentiles(samples_s: list[float]) -> str:
    ordered = sorted(samples_s)

    def at(q: float) -> float:
        return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))] * 1e6

    return (
        f"median {statistics.median(ordered) * 1e6:7.0f}  p90 {at(0.90):7.0f}  "
        f"p99 {at(0.99):7.0f}  max {ordered[-1] * 1e6:7.0f} µs"
    )


async def measure(
    host: str, port: int, cycles: int, period_s: float, device_pid: int | None = None
) -> None:
    robot = ModbusRobot(load_default_device(), host, port, timeout_s=0.5)
    await robot.connect()
    await robot.enable()
    command = (1.0, 0.0, -1.0)
    for _ in range(200):  # warm up the connection and both processes
        await robot.read_fresh()
        await robot.command(command)

    reads: list[float] = []
    writes: list[float] = []
    pairs: list[float] = []
    cpu_client_s = process_cpu_s(None)
    cpu_device_s = process_cpu_s(device_pid) if device_pid is not None else 0.0
    wall_s = time.perf_counter()
    for _ in range(cycles):
        # The round trip itself: a read awaited (read_fresh), then a command (not awaited).
        t0 = time.perf_counter()
        await robot.read_fresh()
        t1 = time.perf_counter()
        await robot.command(command)
        t2 = time.perf_counter()
        reads.append(t1 - t0)
        writes.append(t2 - t1)
        pairs.append(t2 - t0)
        command = (-command[0], 0.0, -command[2])
    wall_s = time.perf_counter() - wall_s
    cpu_client_s = process_cpu_s(None) - cpu_client_s
    print(f"back to back, {cycles} cycles")
    print(f"  read_fresh()      {percentiles(reads)}  (one round trip)")
    print(f"  command()         {percentiles(writes)}  (sent, not awaited)")
    print(f"  both              {percentiles(pairs)}")
    print(f"  CPU per cycle: driver {cpu_client_s / cycles * 1e6:.0f} µs", end="")
    if device_pid is not None:
        cpu_device_s = process_cpu_s(device_pid) - cpu_device_s
        # The simulator also runs its 2 ms physics tick meanwhile; that share is included.
        print(f", device simulator {cpu_device_s / cycles * 1e6:.0f} µs", end="")
    print(f" (over {wall_s:.2f} s of wall time)")

    paced: list[float] = []
    ages: list[float] = []
    overruns = 0
    deadline = time.perf_counter()
    for _ in range(cycles):
        deadline += period_s
        t0 = time.perf_counter()
        state = await robot.read()
        await robot.command(command)
        elapsed = time.perf_counter() - t0
        paced.append(elapsed)
        ages.append(time.monotonic() - state.timestamp_s)
        if elapsed > period_s:
            overruns += 1
        await asyncio.sleep(max(0.0, deadline - time.perf_counter()))
    print(f"paced at {period_s * 1e3:g} ms (asyncio.sleep), {cycles} cycles")
    print(f"  read + command    {percentiles(paced)}  (pipelined: the calls' own time)")
    print(f"  state age         {percentiles(ages)}")
    print(f"  cycles longer than the period: {overruns} ({100 * overruns / cycles:.2f} %)")
    print(f"  reads that waited for their answer: {robot.reads_waited}")
    await robot.disable()
    await robot.close()


class StampedRobot:
    """The driver, noting for each tick how late it started on the loop's grid and how old the
    state it read was (s)."""

    def __init__(self, robot: ModbusRobot, now: Callable[[], float]) -> None:
        self.robot = robot
        self.now = now
        self.loop: ControlLoop | None = None
        self.late_s: list[float] = []
        self.age_s: list[float] = []

    async def read(self) -> RobotState:
        start_s = self.now()
        loop = self.loop
        if loop is not None:
            self.late_s.append(start_s - loop.deadline_s(loop.tick))
        state = await self.robot.read()
        self.age_s.append(self.now() - state.timestamp_s)
        return state

    async def command(self, velocities_mm_s: Vec3) -> None:
        await self.robot.command(velocities_mm_s)

    async def enable(self) -> None:
        await self.robot.enable()

    async def disable(self) -> None:
        await self.robot.disable()

    async def estop(self) -> None:
        await self.robot.estop()

    def emergency_halt(self) -> None:
        self.robot.emergency_halt()


async def run_session_bench(
    port: int, period_s: float, duration_s: float, realtime: bool, cpu: int | None = None
) -> None:
    """A MOTomed session of ``duration_s`` through the driver at ``period_s`` with the default
    safety thresholds, on the controller's clock and real-time set-up (on CPU ``cpu`` only,
    if given)."""
    device = load_default_device()
    tick_gc = TickGc() if realtime else None
    clock = RealClock(between_ticks=tick_gc)
    report = prepare_realtime(fifo=realtime, lock=realtime, cpu=cpu, tick_gc=tick_gc)
    print(f"real-time set-up: {report}")
    driver = ModbusRobot(device, "127.0.0.1", port, timeout_s=0.02, now=clock.now)
    robot = StampedRobot(driver, clock.now)
    loop = ControlLoop(robot, device, clock, period_s=period_s, watchdog_timeout_s=0.5)
    robot.loop = loop
    spec = SessionSpec.model_validate(
        {"session_id": "bench-modbus", "mode": "motomed", "duration_s": duration_s,
         "period_s": period_s}
    )  # fmt: skip
    print(f"load average before: {Path('/proc/loadavg').read_text(encoding='utf-8').strip()}")
    try:
        summary = await run_session(loop, spec, max_s=duration_s + 30.0)
    except TimeoutError as exc:
        print(f"session did not finish: {exc}; state {loop.state}")
        for event in loop.events.drain():
            print(f"  {event}")
        return
    finally:
        await driver.close()
    print(f"load average after:  {Path('/proc/loadavg').read_text(encoding='utf-8').strip()}")
    ticks = len(robot.late_s)
    print(f"session at {1 / period_s:g} Hz, default thresholds, {ticks} ticks:")
    print(
        f"  ended: {summary.final_state} ({summary.reason}); safety events {summary.safety_events}"
    )
    print(f"  tick lateness    {percentiles(robot.late_s)}")
    print(f"  state age        {percentiles(robot.age_s)}")
    print(
        f"  overruns (ticks a whole period late): {loop.overruns}; comm errors {loop.comm_errors}"
    )
    waited = driver.reads_waited
    print(f"  reads that waited for their answer: {waited} ({100 * waited / max(ticks, 1):.2f} %)")
    print(
        f"  commands replaced before the device answered the one before: {driver.commands_replaced}"
    )
    print(
        f"  mean speed {summary.mean_speed_mm_s:.1f} mm/s, RMS error {summary.rms_error_mm:.2f} mm"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=2000)
    parser.add_argument("--period-ms", type=float, default=2.0)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, help="an already running device (default: start one)")
    parser.add_argument("--session", type=float, metavar="S", help="run an S-second session")
    parser.add_argument("--no-realtime", action="store_true", help="session: no real-time set-up")
    parser.add_argument(
        "--pin",
        action="store_true",
        help="session: the loop on CPU 0 and the device simulator (SCHED_FIFO one below the "
        "loop, as by default) on CPU 1",
    )
    args = parser.parse_args()
    if args.session is not None:
        pin = args.pin and len(os.sched_getaffinity(0)) >= 2
        realtime = not args.no_realtime
        sim_args = ["--task", "motomed", *(["--cpu", "1"] if pin else [])]
        if not realtime:
            sim_args.append("--no-realtime")
        with tempfile.TemporaryDirectory() as directory:
            process, port = start_simulator(Path(directory), *sim_args)
            try:
                asyncio.run(
                    run_session_bench(
                        port, args.period_ms / 1e3, args.session, realtime, 0 if pin else None
                    )
                )
            finally:
                process.terminate()
                process.wait(timeout=10.0)
        return
    if args.port is not None:
        asyncio.run(measure(args.host, args.port, args.cycles, args.period_ms / 1e3))
        return
    with tempfile.TemporaryDirectory() as directory:
        process, port = start_simulator(Path(directory))
        try:
            print(f"device simulator on 127.0.0.1:{port} (separate process)")
            asyncio.run(measure("127.0.0.1", port, args.cycles, args.period_ms / 1e3, process.pid))
        finally:
            process.terminate()
            process.wait(timeout=10.0)


if __name__ == "__main__":
    main()
