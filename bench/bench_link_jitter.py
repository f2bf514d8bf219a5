"""Control-loop jitter of the whole controller, with and without the view and browsers.

    .venv/bin/python bench/bench_link_jitter.py [--seconds 15] [--period-ms 2] [--realtime]
                                                [--cases loop link view browsers]
                                                [--processes 2]

Each case runs a MOTomed session with the virtual patient pedalling at T = ``--period-ms`` for
``--seconds`` and records when every tick reads the robot:

- ``loop``: the bare ``ControlLoop`` on a ``RealClock`` with the simulated robot, no link;
- ``link``: the ``ControllerApp`` of ``helrr controller`` (journal, link client to a backend
  running as ``helrr serve`` in a process of its own), the session started through the API;
- ``view``: the same plus the viser view in its own process, fed snapshots at 60 Hz;
- ``browsers``: the same plus a browser on the view (a viser client reading every frame, in its
  own process) and one on the backend's live session stream (in its own process).

``--cpu N`` runs the loop on CPU N (``helrr controller --cpu N``) and keeps everything else
off it: this bench, its backend, the view and the browsers (a real-time CPU of its own).

``--processes 2`` (the default, as ``helrr controller`` runs) puts the loop in its real-time
process of its own (``controller.loop_process``) and measures there: the loop counts every
tick's lateness into a shared-memory histogram (10 µs bins, ``controller.channels``), read
here before and after the measured interval, so lateness p50 / p99 / max are given to the bin's
upper edge and the period error is not measured (``-``). ``--processes 1`` runs the loop in
this process beside the link and the view, as ``helrr controller --one-process``.

It prints per case the lateness of each tick start after its deadline on the loop's grid
(t0 + k·T) and the deviation of each period from T, p50 / p99 / max in ms, the ticks that began
a whole period late (overruns) and this process's CPU share. The DESIGN target: p99 lateness
below half a period with the view open and a browser connected. ``--realtime`` runs the loop
with the controller's real-time set-up (SCHED_FIFO, mlockall, the garbage collector between
ticks; granted only with the privilege; the view and browsers stay at normal priority); the
clock spins the last 0.5 ms before each deadline either way (``RealClock``'s default).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_link_latency import Backend, Rig, StampedRobot, machine_line, until

from controller.channels import lateness_figures
from controller.clock import RealClock
from controller.device import DEFAULT_DEVICE_PATH, load_default_device
from controller.link.client import Backoff
from controller.link.runner import ControllerApp, ControllerOptions
from controller.loop import ControlLoop
from controller.realtime import TickGc, keep_off_cpu, prepare_realtime
from controller.robot.patient import VirtualPatient
from controller.robot.sim import SimRobot
from controller.session import SafetyConfig, SessionSpec, TrajectorySpec
from controller.states import State
from controller.trajectory import DEFAULT_CIRCLE

CASES = ("loop", "link", "view", "browsers")


def figures(robot: StampedRobot, period_s: float) -> dict[str, float]:
    stamps = np.asarray(robot.stamps)
    late_ms = np.asarray(robot.late) * 1e3
    error_ms = np.abs(np.diff(stamps) - period_s) * 1e3
    return {
        "ticks": float(len(stamps)),
        "late_p50": float(np.percentile(late_ms, 50)),
        "late_p99": float(np.percentile(late_ms, 99)),
        "late_max": float(late_ms.max()),
        "err_p50": float(np.percentile(error_ms, 50)),
        "err_p99": float(np.percentile(error_ms, 99)),
        "err_max": float(error_ms.max()),
        "overruns": float(np.count_nonzero(late_ms >= period_s * 1e3)),
        "late_15_per_10k": float(np.count_nonzero(late_ms > 1.5 * period_s * 1e3))
        * 10_000
        / len(late_ms),
        "stalls": float(stall_count(late_ms > 1.5 * period_s * 1e3)),
    }


def stall_count(late: np.ndarray) -> int:
    """Runs of consecutive late ticks: one stall of the machine makes a burst of them."""
    return int(np.count_nonzero(np.diff(late.astype(np.int8), prepend=0) == 1))


def steal_ms() -> float:
    """Time the hypervisor ran something else on this VM's CPUs, summed over them, ms
    (``/proc/stat``'s steal column, in USER_HZ ticks of 10 ms; 0 where there is none)."""
    try:
        with open("/proc/stat", encoding="ascii") as stat:
            fields = stat.readline().split()
    except OSError:
        return 0.0
    return float(fields[8]) * 1000.0 / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else 0.0


async def bare_loop(
    seconds: float, period_s: float, realtime: bool, cpu: int | None = None
) -> dict[str, float]:
    device = load_default_device()
    tick_gc = TickGc() if realtime else None
    clock = RealClock(between_ticks=tick_gc)
    patient = VirtualPatient(seed=0)
    sim = SimRobot(device, clock.now, patient=patient)
    sim.place(DEFAULT_CIRCLE.point_at(0.0))
    robot = StampedRobot(sim)
    relaxed = SafetyConfig(max_missed_deadlines=1000)
    loop = ControlLoop(robot, device, clock, period_s=period_s, safety=relaxed)
    robot.loop = loop
    if realtime or cpu is not None:
        # As helrr controller: FIFO, mlockall, GC between ticks, and the CPU when asked for.
        prepare_realtime(fifo=realtime, lock=realtime, cpu=cpu, tick_gc=tick_gc)
    try:
        await loop.run(until=lambda: loop.state is State.READY, max_ticks=1000)
        spec = SessionSpec(
            session_id="bench", mode="motomed", trajectory=TrajectorySpec(kind="circle"),
            duration_s=seconds + 30.0, period_s=period_s, safety=relaxed,
        )  # fmt: skip
        loop.start(spec)
        patient.start_task(spec.trajectory.build(), spec.mode, spec.direction)
        await loop.run_for(round(1.0 / period_s))  # settle
        robot.recording = True
        cpu0, wall0 = time.process_time(), time.perf_counter()
        await loop.run_for(round(seconds / period_s))
        cpu = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
    finally:
        clock.close()
        if tick_gc is not None:
            tick_gc.stop()
    return {**figures(robot, period_s), "cpu": cpu}


async def controller(
    case: str, seconds: float, period_s: float, realtime: bool
) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix="helrr-jitter-") as tmp:
        rig = Rig(Path(tmp), period_s=period_s, view=case != "link", realtime=realtime)
        try:
            await rig.start()
            await asyncio.to_thread(rig.start_session, seconds)
            await until(lambda: rig.robot.session_t0 is not None, 10.0)
            if case == "browsers":
                await asyncio.to_thread(rig.open_live_browser, Path(tmp) / "live.json")
                await asyncio.to_thread(rig.open_view_browser)
            await asyncio.sleep(2.0)  # settle (browsers connect, the view draws)
            rig.robot.recording = True
            cpu0, wall0 = time.process_time(), time.perf_counter()
            await asyncio.sleep(seconds)
            rig.robot.recording = False
            cpu = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
            state = rig.app.loop.state
        finally:
            await rig.stop()
    if state is not State.RUNNING:
        print(f"  note: the session ended up {state.value} during the run")
    return {**figures(rig.robot, period_s), "cpu": cpu}


class SplitRig(Rig):
    """``Rig`` with the loop in its own process: the lateness comes from its histogram."""

    def __init__(
        self, directory: Path, *, period_s: float, view: bool, realtime: bool, cpu: int | None
    ) -> None:
        self.directory = directory
        self.period_s = period_s
        self.backend = Backend(directory)
        relaxed = SafetyConfig(max_missed_deadlines=1000)
        self.app = ControllerApp(ControllerOptions(
            device_path=DEFAULT_DEVICE_PATH, backend_url=self.backend.url,
            token=self.backend.robot_token, data_dir=directory / "controller",
            view_port=0 if view else None, period_s=period_s, idle_safety=relaxed,
            backoff=Backoff(initial_s=0.1, max_s=1.0), realtime=realtime, loop_process=True,
            cpu=cpu,
        ))  # fmt: skip
        self.browsers = []
        self.session_id = 0
        self.task = None


async def split_controller(
    case: str, seconds: float, period_s: float, realtime: bool, cpu: int | None = None
) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix="helrr-jitter-") as tmp:
        rig = SplitRig(
            Path(tmp), period_s=period_s, view=case != "link", realtime=realtime, cpu=cpu
        )
        try:
            await rig.start()
            await asyncio.to_thread(rig.start_session, seconds)
            await until(lambda: rig.app.loop.state is State.RUNNING, 10.0)
            if case == "browsers":
                await asyncio.to_thread(rig.open_live_browser, Path(tmp) / "live.json")
                await asyncio.to_thread(rig.open_view_browser)
            await asyncio.sleep(2.0)  # settle (browsers connect, the view draws)
            assert rig.app.channels is not None
            histogram = rig.app.channels.lateness
            before = histogram.snapshot()
            cpu0, wall0 = time.process_time(), time.perf_counter()
            await asyncio.sleep(seconds)
            after = histogram.snapshot()
            cpu = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
            state = rig.app.loop.state
        finally:
            await rig.stop()
    if state is not State.RUNNING:
        print(f"  note: the session ended up {state.value} during the run")
    counts = [b - a for a, b in zip(before, after, strict=True)]
    nan = float("nan")
    return {**lateness_figures(counts, period_s), "err_p50": nan, "err_p99": nan,
            "err_max": nan, "cpu": cpu}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=15.0, help="measured time per case")
    parser.add_argument("--period-ms", type=float, default=2.0, help="control period (2)")
    parser.add_argument("--realtime", action="store_true", help="ask for SCHED_FIFO")
    parser.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    parser.add_argument(
        "--processes",
        type=int,
        choices=(1, 2),
        default=2,
        help="2: the loop in its own process (the default); 1: beside the link",
    )
    parser.add_argument(
        "--cpu",
        type=int,
        default=None,
        metavar="N",
        help="the loop on CPU N (helrr controller --cpu N) and everything else, this bench's "
        "backend, view and browsers included, kept off it",
    )
    args = parser.parse_args()
    if args.cpu is not None:
        if args.processes != 2:
            parser.error("--cpu needs --processes 2 (the loop in a process of its own)")
        # Before any process starts: they inherit this mask, the loop's process pins itself.
        keep_off_cpu(args.cpu)
    logging.basicConfig(
        level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    period_s = args.period_ms / 1000.0
    print(machine_line())
    print(f"T = {args.period_ms:g} ms, {args.seconds:g} s per case, SCHED_FIFO "
          f"{'asked for' if args.realtime else 'not asked for'}, controller cases with the "
          f"loop {'in its own process' if args.processes == 2 else 'beside the link'}"
          + ("" if args.cpu is None else f", on CPU {args.cpu} alone")
          + " (CPU: this process)")  # fmt: skip
    print(f"{'case':9s} {'ticks':>6s} | {'late p50':>8s} {'p99':>6s} {'max':>6s} | "
          f"{'|dT-T| p50':>10s} {'p99':>6s} {'max':>6s} | {'>1.5T/10k':>9s} {'stalls':>6s} "
          f"{'overruns':>8s} {'CPU':>5s} {'steal':>6s}")  # fmt: skip
    for case in args.cases:
        if args.cpu is not None:
            keep_off_cpu(args.cpu)  # again: the bare loop pinned this thread to the loop's CPU
        stolen_before = steal_ms()
        if case == "loop":
            result = asyncio.run(bare_loop(args.seconds, period_s, args.realtime, args.cpu))
        elif args.processes == 2:
            result = asyncio.run(
                split_controller(case, args.seconds, period_s, args.realtime, args.cpu)
            )
        else:
            result = asyncio.run(controller(case, args.seconds, period_s, args.realtime))
        print(f"{case:9s} {result['ticks']:6.0f} | {result['late_p50']:8.3f} "
              f"{result['late_p99']:6.3f} {result['late_max']:6.2f} | {result['err_p50']:10.3f} "
              f"{result['err_p99']:6.3f} {result['err_max']:6.2f} | "
              f"{result['late_15_per_10k']:9.1f} {result.get('stalls', math.nan):6.0f} "
              f"{result['overruns']:8.0f} {result['cpu'] * 100:4.0f}% "
              f"{steal_ms() - stolen_before:6.0f}")  # fmt: skip
    print("(times in ms; late = tick start after its deadline t0 + k·T; stalls: runs of "
          "consecutive ticks later than 1.5 T (- where only the loop process's histogram is "
          "read); steal: CPU time the hypervisor took from this "
          "VM during the case (its start-up included), summed over its CPUs; load average now "
          + ", ".join(f"{x:.2f}" for x in os.getloadavg()) + ")")  # fmt: skip


if __name__ == "__main__":
    main()
