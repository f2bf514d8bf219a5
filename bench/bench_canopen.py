"""The CANopen path's figures: the trajectory experiment (Figs. 5–6) through CanopenRobot and the
CiA 402 drive simulator at 500 Hz, against the pure simulator; loop lateness and SYNC period;
frames per second and the load they would put on a 1 Mbit/s bus.

    .venv/bin/python bench/bench_canopen.py [--duration 10] [--cases circle-outside,...]
        [--sim-args "--sync-spin-s 0"] [--no-pin] [--transport helrr_shm|udp_multicast]

Two processes, as the end-to-end test and a robot PC run them: each case runs the real
``ControlLoop`` (supervisor, Kalman filter, limiter) in this process on a ``RealClock`` at 2 ms
(sleep-then-spin, SCHED_FIFO, memory locked, garbage collector frozen, as ``helrr controller``'s
loop process does: ``controller.realtime``), driving a ``CanopenRobot`` over the shared-memory bus
(``controller.robot.can_shm``; ``--transport udp_multicast``: python-can's UDP bridge) to ``helrr
robot drive-sim`` in a process of its own (SCHED_FIFO one below the loop, its SYNC-window
receiver), pinned to CPUs 0 and 1 where there are two (``--no-pin``: not pinned). The simulator
process gets the case's start (``--start-mm``) and the seeds ``controller.experiments.run_case``
derives, and its patient begins as soon as the drives are enabled (``--task-anywhere``), as the
reference's does at the session's start; the reference convergence times come from ``run_case`` on
a virtual clock. A third process counts the frames on the bus (it unpacks every one, which the
loop's process should not pay for). The supervisor's two timing thresholds are widened
(``stale_periods`` 50, ``max_missed_deadlines`` 1000, ``frozen_force_s`` 0.5), and so are the bus's
heartbeat (25 × 20 ms) and RPDO-timeout (250 periods) budgets, so that a loaded machine's stall
does not end a case early; the reads older than the default staleness bound are counted.

Bus load: each frame is counted as a CAN 2.0A data frame of 47 + 8·n bits (n data bytes) plus
the worst-case stuff bits (one per 4 bits of the 34 + 8·n stuffed bits), at 1 Mbit/s.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import random
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import can
import numpy as np

from controller.clock import RealClock
from controller.device import DEVICES_DIR, load_device
from controller.experiments import (
    TRAJECTORY_CASES,
    CaseRun,
    ExperimentCase,
    RunConfig,
    arrays_from_chunks,
    run_case,
    trajectory_for,
    trajectory_metrics,
)
from controller.kinematics import Vec3
from controller.loop import ControlLoop, run_session
from controller.realtime import TickGc, prepare_realtime
from controller.robot.base import RobotState
from controller.robot.can_bus import open_bus
from controller.robot.canopen import CanopenRobot
from controller.safety import SafetyEvent
from controller.session import SafetyConfig, SessionSpec, TrajectorySpec
from controller.states import State

PERIOD_S = 0.002
BITRATE = 1_000_000


def frame_bits(data_bytes: int) -> tuple[int, int]:
    """(nominal, worst case with stuff bits) length of a CAN 2.0A data frame, bits."""
    nominal = 47 + 8 * data_bytes
    stuffed = 34 + 8 * data_bytes
    return nominal, nominal + (stuffed - 1) // 4


def sniff(transport: str, channel: str, port: int, out: Path) -> None:
    """The frame counter's process: every frame on the bus by payload length from SIGUSR1 to
    SIGTERM, written to ``out`` as JSON with the seconds counted; ``out`` + ".ready" once it
    listens."""
    if transport == "udp_multicast":
        bus: can.BusABC = can.Bus(interface="udp_multicast", channel=channel, port=port, fd=False)
    else:
        bus = open_bus(transport, channel, BITRATE)
    by_length: Counter[int] = Counter()
    stop = False
    started = math.nan

    def begin(*_: object) -> None:
        nonlocal started
        by_length.clear()
        started = time.monotonic()

    def finish(*_: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGUSR1, begin)
    signal.signal(signal.SIGTERM, finish)
    out.with_name(out.name + ".ready").write_text("ready\n", encoding="utf-8")
    while not stop:
        msg = bus.recv(0.1)
        if msg is not None and not msg.is_error_frame:
            by_length[len(msg.data)] += 1
    elapsed = time.monotonic() - started
    bus.shutdown()
    out.write_text(json.dumps({"seconds": elapsed, "by_length": by_length}), encoding="utf-8")


CPUS = frozenset(os.sched_getaffinity(0))
"""This process's CPUs before the loop's thread is pinned (its children get them all back)."""


def _every_cpu() -> None:
    os.sched_setaffinity(0, CPUS)


class Process:
    """A child process on every CPU; ``stop()`` ends it with SIGTERM."""

    def __init__(self, argv: list[str], log: Path) -> None:
        self.log = log
        with log.open("ab") as out:
            self.process = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL,
                                            preexec_fn=_every_cpu)  # fmt: skip  # noqa: PLW1509

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(10.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


def bus_device_file(directory: Path, transport: str) -> tuple[Path, str, int]:
    """The shipped CANopen device file on a bus of this run's own (``helrr_shm``: a name;
    ``udp_multicast``: a group and port), with the widened heartbeat and RPDO-timeout budgets
    (module docstring); the path, the channel and the port (0 where there is none)."""
    text = (DEVICES_DIR / "helrr-canopen.toml").read_text(encoding="utf-8")
    text = text.replace('interface = "socketcan"', f'interface = "{transport}"', 1)
    port = 0
    if transport == "udp_multicast":
        channel = f"239.75.{random.randint(1, 254)}.{random.randint(1, 254)}"
        port = random.randint(20000, 60000)
        text += f"\n[canopen.bus]\nport = {port}\nfd = false\n"
    else:
        channel = f"bench-{os.getpid()}-{random.getrandbits(32):08x}"
    text = text.replace('channel = "can0"', f'channel = "{channel}"', 1)
    text = text.replace("heartbeat_misses = 3 ", "heartbeat_misses = 25 ", 1)
    text = text.replace("sync_loss_periods = 25 ", "sync_loss_periods = 250 ", 1)
    path = directory / "helrr-canopen-bench.toml"
    path.write_text(text, encoding="utf-8")
    return path, channel, port


class TimedRobot:
    """CanopenRobot, noting each read's lateness after its tick's deadline and its SYNC time."""

    def __init__(self, robot: CanopenRobot) -> None:
        self.robot = robot
        self.loop: ControlLoop | None = None
        self.late_s: list[float] = []
        self.sync_s: list[float] = []
        self.ages_s: list[float] = []
        self.recording = False

    def __getattr__(self, name: str) -> Any:
        return getattr(self.robot, name)

    async def read(self) -> RobotState:
        now = time.monotonic()
        state = await self.robot.read()
        if self.recording and self.loop is not None:
            self.late_s.append(now - self.loop.deadline_s(self.loop.tick))
            self.sync_s.append(self.robot._sync_s)
            self.ages_s.append(now - min(state.timestamp_s, state.force_timestamp_s))
        return state

    async def command(self, velocities_mm_s: Vec3) -> None:
        await self.robot.command(velocities_mm_s)

    async def enable(self) -> None:
        await self.robot.enable()

    async def disable(self) -> None:
        await self.robot.disable()

    async def estop(self) -> None:
        await self.robot.estop()


async def run_canopen_case(
    case: ExperimentCase, config: RunConfig, options: argparse.Namespace, directory: Path
) -> tuple[CaseRun, dict[str, Any]]:
    device_path, channel, port = bus_device_file(directory, options.transport)
    device = load_device(device_path)
    assert device.canopen is not None
    assert (device.canopen.heartbeat_misses, device.canopen.sync_loss_periods) == (25, 250)
    rng = random.Random(config.seed)  # the seeds of controller.experiments.run_case_async
    robot_seed, patient_seed = rng.getrandbits(32), rng.getrandbits(32)
    pin = not options.no_pin and len(CPUS) >= 2
    ready = directory / f"{case.name}.ready"
    start = ",".join(f"{v:g}" for v in case.start_mm)
    simulator = Process(
        [sys.executable, "-m", "controller.robot.drive_sim", "--device", str(device_path),
         "--task", case.mode, "--direction", case.direction, "--task-anywhere",
         "--start-mm", start, "--seed", str(robot_seed), "--patient-seed", str(patient_seed),
         "--ready-file", str(ready), *(["--cpu", "1"] if pin else []),
         *shlex.split(options.sim_args)],
        directory / f"{case.name}.drive_sim.log",
    )  # fmt: skip
    counts = directory / f"{case.name}.frames.json"
    # Started before the loop: a fork of the loop's locked, real-time process stalls it.
    sniffer = Process([sys.executable, __file__, "--sniff", options.transport, channel,
                       str(port), str(counts)],
                      directory / f"{case.name}.sniffer.log")  # fmt: skip
    deadline_s = time.monotonic() + 30.0
    sniffer_ready = counts.with_name(counts.name + ".ready")
    while not (ready.exists() and sniffer_ready.exists()):
        if simulator.process.poll() is not None or time.monotonic() > deadline_s:
            raise RuntimeError(f"drive-sim did not start: {simulator.log.read_text()[-2000:]}")
        await asyncio.sleep(0.05)
    clock = RealClock()  # sleep-then-spin, as helrr controller's loop
    canopen_robot = CanopenRobot(device, clock.now, period_s=PERIOD_S)
    robot = TimedRobot(canopen_robot)
    relaxed = SafetyConfig(stale_periods=50.0, max_missed_deadlines=1000, frozen_force_s=0.5)
    loop = ControlLoop(robot, device, clock, period_s=PERIOD_S, safety=relaxed,  # type: ignore[arg-type]
                       arm_after_ticks=1, approach=False)  # fmt: skip
    robot.loop = loop
    trajectory = trajectory_for(case.mode)
    spec = SessionSpec(
        session_id=f"bench-canopen-{case.name}", mode=case.mode,
        trajectory=TrajectorySpec(kind=trajectory.kind), direction=case.direction,
        params=config.params, duration_s=config.duration_s, period_s=PERIOD_S, safety=relaxed,
    )  # fmt: skip
    tick_gc = TickGc()
    clock.between_ticks = tick_gc
    try:
        await canopen_robot.connect()
        for _ in range(5):  # a stall before arming latches a fault: reset and try again
            await loop.run(until=lambda: loop.state is State.READY, max_ticks=2500)
            if loop.state is State.READY:
                break
            loop.reset(by="bench")
        if loop.state is not State.READY:
            raise RuntimeError(f"case {case.name}: the CANopen robot did not become ready")
        sniffer.process.send_signal(signal.SIGUSR1)
        tick_gc.start()  # as the controller's real-time mode does: collections between ticks
        robot.recording = True
        started = time.monotonic()
        try:
            summary = await run_session(loop, spec, max_s=config.duration_s + 10.0)
        except TimeoutError:
            kinds = [
                f"{e.kind}: {e.message}" for e in loop.events.drain() if isinstance(e, SafetyEvent)
            ][:4]
            raise RuntimeError(f"case {case.name}: the session did not end (state "
                               f"{loop.state.value}, safety events {kinds})") from None  # fmt: skip
        elapsed = time.monotonic() - started
        robot.recording = False
    finally:
        tick_gc.stop()
        sniffer.stop()
        await canopen_robot.close()
        simulator.stop()
    frames = json.loads(counts.read_text(encoding="utf-8"))
    events = loop.events.drain()
    run = CaseRun(
        case=case, config=config, trajectory=trajectory,
        columns=arrays_from_chunks(loop.telemetry.record.drain()),
        safety_events=tuple(e.kind for e in events if isinstance(e, SafetyEvent)),
        final_state=summary.final_state.value, end_reason=summary.reason, finished=True,
    )  # fmt: skip
    timing = {
        "late_ms": np.array(robot.late_s) * 1e3,
        "sync_period_ms": np.diff(np.array(robot.sync_s)) * 1e3,
        "ages_ms": np.array(robot.ages_s) * 1e3,
        "frames": Counter({int(k): v for k, v in frames["by_length"].items()}),
        "frame_seconds": frames["seconds"],
        "elapsed_s": elapsed,
        "late_pdos": canopen_robot.late_pdos,
        "syncs": canopen_robot.syncs_sent,
        "sim_log": simulator.log.read_text(errors="replace").strip().splitlines()[-1:],
    }
    return run, timing


def convergence(run: CaseRun) -> tuple[str, float | None]:
    """The paper's criterion for the case: 5 mm on the circle, 10 % of the start on the line."""
    metrics = trajectory_metrics(run)
    if run.case.mode == "motomed":
        return "to 5 mm", metrics.time_to_5mm_s
    return "to 10 %", metrics.time_to_10pct_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0, help="session length per case, s")
    parser.add_argument("--cases", help="comma-separated case names (default: all four)")
    parser.add_argument("--sim-args", default="", help="more options for helrr robot drive-sim")
    parser.add_argument("--no-pin", action="store_true",
                        help="do not pin the loop and the simulator to CPUs 0 and 1")  # fmt: skip
    parser.add_argument(
        "--transport",
        choices=("helrr_shm", "udp_multicast"),
        default="helrr_shm",
        help="the simulated bus between the processes (default helrr_shm)",
    )
    parser.add_argument(
        "--sniff",
        nargs=4,
        metavar=("TRANSPORT", "CHANNEL", "PORT", "OUT"),
        help=argparse.SUPPRESS,
    )  # the frame counter's own process
    args = parser.parse_args()
    if args.sniff:
        sniff(args.sniff[0], args.sniff[1], int(args.sniff[2]), Path(args.sniff[3]))
        return
    cases = TRAJECTORY_CASES
    if args.cases:
        wanted = set(args.cases.split(","))
        cases = tuple(c for c in cases if c.name in wanted)
    config = RunConfig(duration_s=args.duration, period_s=PERIOD_S)
    sys.setswitchinterval(0.001)  # as helrr controller does (controller/link/runner.py)
    pin = not args.no_pin and len(CPUS) >= 2
    report = prepare_realtime(cpu=0 if pin else None)  # after the start-up's threads, as the
    print(f"load average before: {os.getloadavg()}; loop real-time {report}")  # loop process
    print(f"bus between the processes: {args.transport}")
    directory = Path(tempfile.mkdtemp(prefix="bench-canopen-"))
    late_all, sync_all, ages_all = [], [], []
    frames: Counter[int] = Counter()
    seconds = 0.0
    worst = 0.0
    for case in cases:
        reference = run_case(case, config)
        run, timing = asyncio.run(run_canopen_case(case, config, args, directory))
        label, t_ref = convergence(reference)
        _, t_can = convergence(run)
        ratio = None if t_ref is None or t_can is None else t_can / t_ref
        if ratio is not None:
            worst = max(worst, abs(ratio - 1.0))
        print(
            f"{case.name:16s} {label}: simulator {t_ref} s, CANopen {t_can} s, "
            f"ratio {ratio if ratio is None else round(ratio, 4)}; end: {run.end_reason}; "
            f"safety events {len(run.safety_events)} {sorted(set(run.safety_events))}"
        )
        late_all.append(timing["late_ms"])
        sync_all.append(timing["sync_period_ms"])
        ages_all.append(timing["ages_ms"])
        frames += timing["frames"]
        seconds += timing["frame_seconds"]
        print(f"    late PDO reads {timing['late_pdos']} of {timing['syncs']} SYNCs; "
              f"load average now {os.getloadavg()}")  # fmt: skip
        print(f"    drive-sim: {' '.join(timing['sim_log'])}")
    late = np.concatenate(late_all)
    sync = np.concatenate(sync_all)
    ages = np.concatenate(ages_all)
    print(f"convergence: largest |CANopen/simulator − 1| = {worst:.4f} (target ≤ 0.05)")
    print(
        f"loop lateness at read: p50 {np.percentile(late, 50):.3f} ms, p99 "
        f"{np.percentile(late, 99):.3f} ms, max {late.max():.3f} ms ({late.size} ticks)"
    )
    print(f"SYNC period: p50 {np.percentile(sync, 50):.3f} ms, p99 {np.percentile(sync, 99):.3f} "
          f"ms, p1 {np.percentile(sync, 1):.3f} ms, max {sync.max():.3f} ms")  # fmt: skip
    stale = float(np.mean(ages > 2.0 * PERIOD_S * 1e3))
    print(f"state age at read: p50 {np.percentile(ages, 50):.3f} ms, p99 "
          f"{np.percentile(ages, 99):.3f} ms; {stale:.2%} of reads older than the default "
          f"staleness bound 2T = {2 * PERIOD_S * 1e3:g} ms")  # fmt: skip
    total = sum(frames.values())
    nominal = sum(count * frame_bits(n)[0] for n, count in frames.items())
    stuffed = sum(count * frame_bits(n)[1] for n, count in frames.items())
    per_s = total / seconds
    print(
        f"frames: {per_s:.0f} /s ({dict(sorted(frames.items()))} by data length), "
        f"{total / seconds * PERIOD_S:.2f} per SYNC period"
    )
    print(f"bus load at {BITRATE / 1e6:g} Mbit/s: {nominal / seconds / BITRATE:.1%} nominal, "
          f"{stuffed / seconds / BITRATE:.1%} with worst-case stuffing")  # fmt: skip
    print(f"load average after: {os.getloadavg()}")
    assert math.isfinite(per_s)


if __name__ == "__main__":
    main()
