"""Real-time lateness of the control loop at T = 2 ms, per wake-up mechanism and spin window.

Runs the real ``ControlLoop`` on a ``RealClock`` driving a ``SimRobot`` (idle, robot armed:
the full tick runs, without a session) for ``--seconds`` per mechanism, and records when each
tick starts. Prints, per mechanism, the lateness of each tick start after its deadline
(t0 + k·T) and the deviation of each period from T, as p50 / p99 / max in ms, the ticks later
than 1.5 T per 10,000 ticks, the ticks that started a whole period late (the loop's overrun
count), the process CPU share and the spin's own share of a core. The load average is printed
before each mechanism.

The real-time set-up is the controller's (``controller.realtime.prepare_realtime``):
SCHED_FIFO, ``mlockall``, the garbage collector frozen and run between ticks, ``--cpu N``;
each part is reported as granted or not. ``--no-realtime`` leaves all of it out.

    .venv/bin/python bench/bench_jitter.py [--seconds S] [--period-ms T] [--spins-us 0 500 ...]
        [--sleep] [--cpu N] [--no-realtime] [--load N]

``--spins-us`` lists the spin windows measured with the timerfd (0 = the timerfd alone);
``--sleep`` adds the asyncio-sleep fallback with a 1 ms spin. ``--load N`` starts N busy
normal-priority processes for the run (the "loaded machine" case).
"""

from __future__ import annotations

import argparse
import asyncio
import ctypes
import multiprocessing
import os
import platform
import signal
import time
from dataclasses import dataclass

import numpy as np

from controller.clock import RealClock
from controller.device import load_default_device
from controller.kinematics import Vec3
from controller.loop import ControlLoop
from controller.realtime import TickGc, prepare_realtime
from controller.robot.base import RobotState
from controller.robot.sim import SimRobot
from controller.states import State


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


@dataclass(frozen=True)
class Mechanism:
    name: str
    use_timerfd: bool
    spin_s: float


def load_line() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


async def measure(
    mechanism: Mechanism, seconds: float, period_s: float, tick_gc: TickGc | None
) -> dict[str, float | str]:
    clock = RealClock(
        use_timerfd=mechanism.use_timerfd, spin_s=mechanism.spin_s, between_ticks=tick_gc
    )
    try:
        device = load_default_device()
        robot = StampedRobot(SimRobot(device, clock.now))
        loop = ControlLoop(robot, device, clock, period_s=period_s)
        robot.loop = loop
        await loop.run(until=lambda: loop.state is State.READY, max_ticks=1000)
        robot.stamps.clear()
        robot.late.clear()
        overruns_before = loop.overruns
        spun_before = clock.spun_s
        ticks = round(seconds / period_s)
        wall0 = time.perf_counter()
        cpu0 = time.process_time()
        await loop.run_for(ticks)
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        actual_mode = clock.mode
        spun = clock.spun_s - spun_before
    finally:
        clock.close()
    stamps = np.asarray(robot.stamps)
    late_ms = np.asarray(robot.late) * 1e3
    period_error_ms = np.abs(np.diff(stamps) - period_s) * 1e3
    late_15 = np.count_nonzero(late_ms > 1.5 * period_s * 1e3)
    spin_us = mechanism.spin_s * 1e6
    return {
        "mode": f"{actual_mode} {spin_us:.0f}µs" if spin_us else actual_mode,
        "ticks": float(len(stamps)),
        "late_p50": float(np.percentile(late_ms, 50)),
        "late_p99": float(np.percentile(late_ms, 99)),
        "late_max": float(np.max(late_ms)),
        "err_p50": float(np.percentile(period_error_ms, 50)),
        "err_p99": float(np.percentile(period_error_ms, 99)),
        "err_max": float(np.max(period_error_ms)),
        "late_15_per_10k": late_15 * 10_000 / len(late_ms),
        "overruns": float(loop.overruns - overruns_before),
        "cpu": cpu / wall,
        "spin": spun / wall,
    }


def _burn() -> None:
    # Die with the bench even when it is killed (PR_SET_PDEATHSIG = 1).
    ctypes.CDLL(None).prctl(1, signal.SIGKILL)
    while True:
        pass


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="run time per mechanism")
    parser.add_argument("--period-ms", type=float, default=2.0, help="control period")
    parser.add_argument(
        "--spins-us", type=float, nargs="+", default=[0.0, 500.0],
        help="spin windows to measure with the timerfd, µs (0 500)",
    )  # fmt: skip
    parser.add_argument("--sleep", action="store_true", help="add the asyncio-sleep fallback")
    parser.add_argument("--cpu", type=int, default=None, help="pin the loop to this CPU")
    parser.add_argument("--no-realtime", action="store_true", help="no FIFO/mlock/GC set-up")
    parser.add_argument("--load", type=int, default=0, help="busy normal-priority processes")
    args = parser.parse_args()
    period_s = args.period_ms / 1000.0
    mechanisms = [Mechanism("timerfd", True, us / 1e6) for us in args.spins_us]
    if args.sleep:
        mechanisms.append(Mechanism("sleep", False, 0.001))

    burners = [multiprocessing.Process(target=_burn, daemon=True) for _ in range(args.load)]
    for burner in burners:
        burner.start()  # before the FIFO set-up, so they keep normal priority
    tick_gc = None if args.no_realtime else TickGc()
    if args.no_realtime:
        granted = "real-time set-up not asked for"
    else:
        report = prepare_realtime(cpu=args.cpu, tick_gc=tick_gc)
        granted = (
            f"SCHED_FIFO {'granted' if report.fifo else 'not granted'}, mlockall "
            f"{'granted' if report.memory_locked else 'not granted'}, GC frozen, CPU "
            f"{'any' if report.cpu is None else report.cpu}"
        )
    print(
        f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, Python {platform.python_version()}"
    )
    print(
        f"{granted}; T = {args.period_ms:g} ms, {args.seconds:g} s per mechanism, "
        f"{args.load} busy normal-priority processes"
    )
    print(
        f"{'mechanism':17s} {'ticks':>6s} | {'late p50':>8s} {'p99':>6s} {'max':>6s} | "
        f"{'|dT-T| p50':>10s} {'p99':>6s} {'max':>6s} | {'>1.5T/10k':>9s} {'overruns':>8s} "
        f"{'CPU':>5s} {'spin':>5s}"
    )
    try:
        for mechanism in mechanisms:
            print(f"  ({load_line()})")
            r = asyncio.run(measure(mechanism, args.seconds, period_s, tick_gc))
            print(
                f"{r['mode']!s:17s} {r['ticks']:6.0f} | {r['late_p50']:8.3f} "
                f"{r['late_p99']:6.3f} {r['late_max']:6.2f} | {r['err_p50']:10.3f} "
                f"{r['err_p99']:6.3f} {r['err_max']:6.2f} | {r['late_15_per_10k']:9.1f} "
                f"{r['overruns']:8.0f} {float(r['cpu']) * 100:4.0f}% "
                f"{float(r['spin']) * 100:4.0f}%"
            )
    finally:
        for burner in burners:
            burner.kill()
    if tick_gc is not None:
        stats = tick_gc.stats
        print(
            f"GC between ticks: collections per generation {stats.collections}, longest "
            f"{stats.longest_s * 1e3:.3f} ms, put off {stats.deferred}, forced {stats.forced}"
        )
    print(f"({load_line()}; times in ms; late = tick start after its deadline t0 + k·T; "
          "spin = the clock's busy-wait as a share of one core)")  # fmt: skip


if __name__ == "__main__":
    main()
