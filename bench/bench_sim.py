"""Cost of one SimRobot tick: ``read()`` + ``command()`` at a 2 ms control period.

Prints µs per read()+command() pair for the robot alone and with a virtual patient pedalling
the reference circle, with the pedal moving (a constant actuator velocity set-point). The
coroutines are driven directly (no event loop), so the figure is the simulator's own cost.

    .venv/bin/python bench/bench_sim.py [--ticks N] [--period-ms T]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Coroutine
from typing import Any

from controller.device import load_default_device
from controller.robot.patient import VirtualPatient
from controller.robot.sim import SimRobot
from controller.trajectory import DEFAULT_CIRCLE


def _run(coroutine: Coroutine[Any, Any, Any]) -> Any:
    try:
        coroutine.send(None)
    except StopIteration as stop:
        return stop.value
    raise RuntimeError("SimRobot coroutines never suspend")


def bench(with_patient: bool, ticks: int, period_s: float) -> float:
    device = load_default_device()
    clock = [0.0]
    patient = VirtualPatient(seed=1) if with_patient else None
    robot = SimRobot(device, lambda: clock[0], patient=patient, seed=1)
    robot.place(DEFAULT_CIRCLE.point_at(0.75))
    if patient is not None:
        patient.start_task(DEFAULT_CIRCLE, "motomed", "ccw")
    _run(robot.enable())
    command = (2.0, 0.5, -2.0)  # slow drift: the pedal moves, so forward kinematics runs
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(ticks):
            clock[0] += period_s
            _run(robot.read())
            _run(robot.command(command))
        best = min(best, (time.perf_counter() - start) / ticks)
        command = (-command[0], -command[1], -command[2])
    return best * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=20000)
    parser.add_argument("--period-ms", type=float, default=2.0)
    args = parser.parse_args()
    period_s = args.period_ms / 1000.0
    for with_patient in (False, True):
        cost_us = bench(with_patient, args.ticks, period_s)
        label = "with patient" if with_patient else "no patient  "
        print(f"SimRobot {label}: {cost_us:6.1f} µs per read()+command(), T = {args.period_ms} ms")


if __name__ == "__main__":
    main()
