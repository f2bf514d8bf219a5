"""The CANopen path's figures: the trajectory experiment (Figs. 5–6) through CanopenRobot and the
CiA 402 drive simulator at 500 Hz, against the pure simulator; loop lateness and SYNC period;
frames per second and the load they would put on a 1 Mbit/s bus.

    .venv/bin/python bench/bench_canopen.py [--duration 10] [--cases circle-outside,...]

Each case runs the real ``ControlLoop`` (supervisor, Kalman filter, limiter) on a ``RealClock``
at 2 ms, driving a ``CanopenRobot`` whose drives are ``controller.robot.drive_sim`` nodes on
python-can's ``virtual`` bus in this process (the drive simulator's receive thread shares the
interpreter with the loop, as a worst case for the loop's timing; the clock does not spin,
since a spinning loop holds the GIL those threads need), with the same physics
parameters, patient and seeds as ``controller.experiments.run_case``, which gives the reference
convergence times on a virtual clock. The supervisor's two timing thresholds are widened
(``stale_periods`` 50, ``max_missed_deadlines`` 1000, ``frozen_force_s`` 0.5), and so are the
bus's heartbeat (25 × 20 ms) and RPDO-timeout (250 periods) budgets, so that a loaded machine's
stall does not end a case early; the reads older than the default staleness bound are counted.

Bus load: each frame is counted as a CAN 2.0A data frame of 47 + 8·n bits (n data bytes) plus
the worst-case stuff bits (one per 4 bits of the 34 + 8·n stuffed bits), at 1 Mbit/s.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import gc
import math
import os
import random
import sys
import time
import uuid
from collections import Counter
from typing import Any

import can
import canopen
import numpy as np

from controller.clock import RealClock
from controller.device import DEVICES_DIR, load_default_device, load_device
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
from controller.robot.base import RobotState
from controller.robot.canopen import CanopenRobot
from controller.robot.drive_sim import DriveSimulator
from controller.robot.factory import sim_config_from_options
from controller.robot.patient import VirtualPatient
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


class Recorder(can.Listener):
    """Counts every frame on the bus by payload length."""

    def __init__(self) -> None:
        self.by_length: Counter[int] = Counter()
        self.recording = False

    def on_message_received(self, msg: can.Message) -> None:
        if self.recording and not msg.is_error_frame:
            self.by_length[len(msg.data)] += 1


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
    case: ExperimentCase, config: RunConfig
) -> tuple[CaseRun, dict[str, Any]]:
    shipped = load_device(DEVICES_DIR / "helrr-canopen.toml")
    assert shipped.canopen is not None
    # Wider heartbeat and RPDO-timeout budgets: a stall of this process must not end a case.
    device = dataclasses.replace(shipped, canopen=dataclasses.replace(
        shipped.canopen, heartbeat_misses=25, sync_loss_periods=250))  # fmt: skip
    physics = sim_config_from_options(load_default_device())
    rng = random.Random(config.seed)  # the seeds of controller.experiments.run_case_async
    robot_seed, patient_seed = rng.getrandbits(32), rng.getrandbits(32)
    channel = f"bench-{uuid.uuid4().hex}"
    sim_network = canopen.Network(can.Bus(interface="virtual", channel=channel))
    sim_network.connect()
    patient = VirtualPatient(seed=patient_seed)
    # No spin: a spinning loop holds the GIL that the bus's receive threads need.
    clock = RealClock(spin_s=0.0)
    simulator = DriveSimulator(device, sim_network, now=clock.now, patient=patient,
                               sim_config=physics, seed=robot_seed)  # fmt: skip
    simulator.robot.place(case.start_mm)
    simulator.start()
    network = canopen.Network(can.Bus(interface="virtual", channel=channel))
    network.connect()
    recorder = Recorder()  # a bus member of its own sees every frame, the controller's too
    sniffer = can.Bus(interface="virtual", channel=channel)
    sniffer_notifier = can.Notifier(sniffer, [recorder])
    canopen_robot = CanopenRobot(device, clock.now, network=network, period_s=PERIOD_S)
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
    try:
        await canopen_robot.connect()
        for _ in range(5):  # a stall before arming latches a fault: reset and try again
            await loop.run(until=lambda: loop.state is State.READY, max_ticks=2500)
            if loop.state is State.READY:
                break
            loop.reset(by="bench")
        if loop.state is not State.READY:
            raise RuntimeError(f"case {case.name}: the CANopen robot did not become ready")
        patient.start_task(trajectory, case.mode, case.direction)
        gc.collect()
        gc.freeze()  # as the controller's real-time mode does: no full collection mid-session
        robot.recording = recorder.recording = True
        started = time.monotonic()
        summary = await run_session(loop, spec, max_s=config.duration_s + 10.0)
        elapsed = time.monotonic() - started
        robot.recording = recorder.recording = False
    finally:
        await canopen_robot.close()
        simulator.stop()
        network.disconnect()
        sim_network.disconnect()
        sniffer_notifier.stop()
        sniffer.shutdown()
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
        "frames": recorder.by_length,
        "elapsed_s": elapsed,
        "late_pdos": canopen_robot.late_pdos,
        "syncs": canopen_robot.syncs_sent,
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
    args = parser.parse_args()
    cases = TRAJECTORY_CASES
    if args.cases:
        wanted = set(args.cases.split(","))
        cases = tuple(c for c in cases if c.name in wanted)
    config = RunConfig(duration_s=args.duration, period_s=PERIOD_S)
    sys.setswitchinterval(0.001)  # as helrr controller does (controller/link/runner.py)
    print(f"load average before: {os.getloadavg()}")
    late_all, sync_all, ages_all = [], [], []
    frames: Counter[int] = Counter()
    seconds = 0.0
    worst = 0.0
    for case in cases:
        reference = run_case(case, config)
        run, timing = asyncio.run(run_canopen_case(case, config))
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
        seconds += timing["elapsed_s"]
        print(f"    late PDO reads {timing['late_pdos']} of {timing['syncs']} SYNCs; "
              f"load average now {os.getloadavg()}")  # fmt: skip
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
        f"{total / max(1, sum(len(s) for s in sync_all) + len(sync_all)):.2f} per SYNC"
    )
    print(f"bus load at {BITRATE / 1e6:g} Mbit/s: {nominal / seconds / BITRATE:.1%} nominal, "
          f"{stuffed / seconds / BITRATE:.1%} with worst-case stuffing")  # fmt: skip
    print(f"load average after: {os.getloadavg()}")
    assert math.isfinite(per_s)


if __name__ == "__main__":
    main()
