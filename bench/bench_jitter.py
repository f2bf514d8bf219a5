"""Real-time period jitter of the control loop at T = 2 ms: timerfd versus the sleep fallbacks.

Runs the real ``ControlLoop`` on a ``RealClock`` driving a ``SimRobot`` (idle, robot armed:
the full tick runs, without a session) for ``--seconds`` per wake-up mechanism, and records
when each tick starts. Prints, per mechanism, the lateness of each tick start after its
deadline (t0 + k·T) and the deviation of each period from T, as p50 / p99 / max in ms, the
ticks that started a whole period late (the loop's overrun count), and the process CPU share.
SCHED_FIFO is requested first (and reported); without it the figures include the scheduler's
noise of a shared machine.

    .venv/bin/python bench/bench_jitter.py [--seconds S] [--period-ms T] [--modes ...]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import time

import numpy as np

from controller.clock import RealClock, request_realtime_priority
from controller.device import load_default_device
from controller.kinematics import Vec3
from controller.loop import ControlLoop
from controller.robot.base import RobotState
from controller.robot.sim import SimRobot
from controller.states import State

MODES = {
    "timerfd": {"use_timerfd": True},
    "sleep+spin": {"use_timerfd": False},
    "sleep": {"use_timerfd": False, "spin_s": 0.0},
}


class StampedRobot:
    """A SimRobot that notes when each tick reads it: monotonic time and lateness after the
    tick's deadline on the loop's grid."""

    def __init__(self, sim: SimRobot) -> None:
        self.sim = sim
        self.loop: ControlLoop | None = None
        self.stamps: list[float] = []
        self.late: list[float] = []

    async def read(self) -> RobotState:
        now = time.monotonic()
        self.stamps.append(now)
        if self.loop is not None:
            self.late.append(now - self.loop.deadline_s(self.loop.tick))
        return await self.sim.read()

    async def command(self, velocities_mm_s: Vec3) -> None:
        await self.sim.command(velocities_mm_s)

    async def enable(self) -> None:
        await self.sim.enable()

    async def disable(self) -> None:
        await self.sim.disable()

    async def estop(self) -> None:
        await self.sim.estop()


async def measure(mode: str, seconds: float, period_s: float) -> dict[str, float]:
    clock = RealClock(**MODES[mode])  # type: ignore[arg-type]
    try:
        device = load_default_device()
        robot = StampedRobot(SimRobot(device, clock.now))
        loop = ControlLoop(robot, device, clock, period_s=period_s)
        robot.loop = loop
        await loop.run(until=lambda: loop.state is State.READY, max_ticks=1000)
        robot.stamps.clear()
        robot.late.clear()
        overruns_before = loop.overruns
        ticks = round(seconds / period_s)
        wall0 = time.perf_counter()
        cpu0 = time.process_time()
        await loop.run_for(ticks)
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        actual_mode = clock.mode
    finally:
        clock.close()
    stamps = np.asarray(robot.stamps)
    late_ms = np.asarray(robot.late) * 1e3
    period_error_ms = np.abs(np.diff(stamps) - period_s) * 1e3
    return {
        "mode": actual_mode,  # type: ignore[dict-item]
        "ticks": float(len(stamps)),
        "late_p50": float(np.percentile(late_ms, 50)),
        "late_p99": float(np.percentile(late_ms, 99)),
        "late_max": float(np.max(late_ms)),
        "err_p50": float(np.percentile(period_error_ms, 50)),
        "err_p99": float(np.percentile(period_error_ms, 99)),
        "err_max": float(np.max(period_error_ms)),
        "overruns": float(loop.overruns - overruns_before),
        "cpu": cpu / wall,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="run time per mechanism")
    parser.add_argument("--period-ms", type=float, default=2.0, help="control period")
    parser.add_argument("--modes", nargs="+", choices=sorted(MODES), default=list(MODES))
    args = parser.parse_args()
    period_s = args.period_ms / 1000.0
    fifo = request_realtime_priority()
    print(
        f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, Python {platform.python_version()}, load average "
        + ", ".join(f"{x:.2f}" for x in os.getloadavg())
    )
    print(
        f"SCHED_FIFO: {'granted' if fifo else 'not granted'}; T = {args.period_ms:g} ms, "
        f"{args.seconds:g} s per mechanism"
    )
    print(
        f"{'mechanism':11s} {'ticks':>6s} | {'late p50':>8s} {'p99':>6s} {'max':>6s} | "
        f"{'|dT-T| p50':>10s} {'p99':>6s} {'max':>6s} | {'overruns':>8s} {'CPU':>5s}"
    )
    for mode in args.modes:
        r = asyncio.run(measure(mode, args.seconds, period_s))
        print(
            f"{r['mode']!s:11s} {r['ticks']:6.0f} | {r['late_p50']:8.3f} {r['late_p99']:6.3f} "
            f"{r['late_max']:6.2f} | {r['err_p50']:10.3f} {r['err_p99']:6.3f} "
            f"{r['err_max']:6.2f} | {r['overruns']:8.0f} {r['cpu'] * 100:4.0f}%"
        )
    print("(times in ms; late = tick start after its deadline t0 + k·T)")


if __name__ == "__main__":
    main()
