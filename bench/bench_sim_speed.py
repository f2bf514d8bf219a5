"""Simulated seconds per wall second for a MOTomed session on virtual time.

The real ``ControlLoop`` on a ``SimClock`` drives a ``SimRobot`` with a virtual patient through
a 10-minute (default) 500 Hz MOTomed session with telemetry on: every chunk is published to
the record queue and drained by a consumer task, as the journal would. Prints the speed-up
(simulated s / wall s), the loop's cost per tick in wall and CPU time, and the session
summary. ``--profile`` prints the top functions by own time instead of timing the full run.

    .venv/bin/python bench/bench_sim_speed.py [--minutes M] [--period-ms T] [--profile]
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import os
import platform
import pstats
import time

from controller import core
from controller.clock import SimClock
from controller.device import load_default_device
from controller.loop import ControlLoop, SessionSummary, run_session
from controller.robot.patient import VirtualPatient
from controller.robot.sim import SimRobot
from controller.session import SessionSpec
from controller.states import State
from controller.telemetry import TelemetryChunk


async def session(minutes: float, period_s: float) -> tuple[SessionSummary, float, float, int]:
    device = load_default_device()
    clock = SimClock()
    patient = VirtualPatient(seed=1)
    robot = SimRobot(device, clock.now, patient=patient, seed=1)
    robot.place((0.0, -670.0, 620.0))
    loop = ControlLoop(robot, device, clock, period_s=period_s)
    await loop.run(until=lambda: loop.state is State.READY, max_ticks=1000)
    spec = SessionSpec(
        session_id="bench", mode="motomed", duration_s=minutes * 60.0, period_s=period_s
    )
    patient.start_task(spec.trajectory.build(), "motomed", "ccw")

    drained: list[TelemetryChunk] = []

    async def journal() -> None:
        while True:
            drained.append(await loop.telemetry.record.get())

    consumer = asyncio.create_task(journal())
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    summary = await run_session(loop, spec, max_s=minutes * 60.0 + 30.0)
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    await asyncio.sleep(0)
    consumer.cancel()
    samples = sum(chunk.n_samples for chunk in drained) + loop.telemetry.pending_samples
    return summary, wall, cpu, samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="active session length")
    parser.add_argument("--period-ms", type=float, default=2.0, help="control period")
    parser.add_argument("--profile", action="store_true", help="profile a 1-minute session")
    args = parser.parse_args()
    period_s = args.period_ms / 1000.0
    print(
        f"machine: {platform.platform()}, {platform.python_implementation()} "
        f"{platform.python_version()}, {os.cpu_count()} CPUs, load average "
        + ", ".join(f"{x:.2f}" for x in os.getloadavg())
    )
    print(f"{core.describe()} (HELRR_PURE_CORE=1 runs the sources)")
    if args.profile:
        profiler = cProfile.Profile()
        profiler.enable()
        asyncio.run(session(1.0, period_s))
        profiler.disable()
        pstats.Stats(profiler).sort_stats("tottime").print_stats(25)
        return
    summary, wall, cpu, samples = asyncio.run(session(args.minutes, period_s))
    ticks = summary.samples
    print(
        f"MOTomed session, {args.minutes:g} min active at {1.0 / period_s:.0f} Hz, virtual "
        f"patient, telemetry on ({samples} samples drained)"
    )
    print(f"simulated {summary.duration_s:.1f} s in {wall:.2f} s wall ({cpu:.2f} s CPU)")
    print(f"speed-up: {summary.duration_s / wall:.1f}x wall, {summary.duration_s / cpu:.1f}x CPU")
    print(f"per tick: {wall / ticks * 1e6:.1f} µs wall, {cpu / ticks * 1e6:.1f} µs CPU")
    print(
        f"session: {summary.reason}, {summary.cycles} cycles, "
        f"{summary.mean_speed_mm_s:.1f} mm/s mean, RMS error {summary.rms_error_mm:.2f} mm, "
        f"dropped samples {summary.dropped_samples}"
    )


if __name__ == "__main__":
    main()
