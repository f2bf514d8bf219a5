"""Bench the leg model's per-tick cost: ``estimate_angles`` alone, and the supervisor's
``check`` with and without a session leg (the ``rom_limit`` check's share of a tick).

    .venv/bin/python bench/bench_leg.py [--calls 50000]
    HELRR_PURE_CORE=1 .venv/bin/python bench/bench_leg.py     # the Python sources

Prints µs per call (best of 5 runs), which core form ran (compiled or pure) and the load
average, at points along the default circle.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Callable

from controller import core
from controller.device import load_default_device
from controller.kinematics import inverse
from controller.leg import LegModel, estimate_angles
from controller.safety import SafetyInputs, SafetySupervisor
from controller.session import LegSpec, SafetyConfig
from controller.trajectory import DEFAULT_CIRCLE


def _per_call_us(fn: Callable[[], object], calls: int, repeats: int = 5) -> float:
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, time.perf_counter() - start)
    return best / calls * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=50_000)
    args = parser.parse_args()
    device = load_default_device()
    points = DEFAULT_CIRCLE.sample(64)
    leg = LegModel(430.0, 400.0, -1050.0, 936.0, 0.0, 67.08)
    spec = LegSpec(thigh_mm=430.0, calf_mm=400.0, hip_mm=(-1050.0, 936.0),
                   ankle_offset_mm=(0.0, 67.08))  # fmt: skip
    state = {"k": 0}

    def angles() -> object:
        k = state["k"] = (state["k"] + 1) % len(points)
        p = points[k]
        return estimate_angles(p[1], p[2], leg)

    def checker(with_leg: bool) -> Callable[[], object]:
        supervisor = SafetySupervisor(device.limits, device.geometry, SafetyConfig(), 0.002)
        supervisor.set_leg(spec if with_leg else None)
        s = SafetyInputs(session_active=True, running=True, flags=1)
        s.lengths_mm = inverse(points[0], device.geometry)
        s.pedal_mm = points[0]
        s.mcf_n = 0.0

        def check() -> object:
            k = state["k"] = (state["k"] + 1) % len(points)
            s.tick += 1
            s.now_s = s.time_s = s.timestamp_s = s.force_timestamp_s = s.tick * 0.002
            s.mcf_n = s.mcf_filtered_n = 1e-3 * (k + 1)  # a live sensor's changing bits
            s.pedal_mm = points[k]
            return supervisor.check(s)

        return check

    print(f"core: {core.describe()}; load average {os.getloadavg()[0]:.2f} "
          f"{os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}")  # fmt: skip
    print(f"estimate_angles                {_per_call_us(angles, args.calls):7.3f} µs/call")
    # Alternate the two so that a load burst on a shared machine hits both alike.
    plain, legged = checker(False), checker(True)
    without = with_leg = math.inf
    for _ in range(5):
        without = min(without, _per_call_us(plain, args.calls, repeats=1))
        with_leg = min(with_leg, _per_call_us(legged, args.calls, repeats=1))
    print(f"SafetySupervisor.check, no leg {without:7.3f} µs/call")
    print(f"SafetySupervisor.check, leg    {with_leg:7.3f} µs/call "
          f"(the ROM check adds {with_leg - without:.3f} µs)")  # fmt: skip


if __name__ == "__main__":
    main()
