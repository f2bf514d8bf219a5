"""Per-tick compute time of the control loop's pure core, in µs (p50 / p99).

One tick's work without the robot and the event loop: forward kinematics, locating the pedal on
the path, the safety supervisor, FPVC planning, the inverse Jacobian and the command limiter,
over a full turn of the reference circle with a realistic force. Each part is timed on its own
and the sum as one pass; the numpy form of the inverse Jacobian is timed beside it to show why
the hot path stays in plain floats.

    .venv/bin/python bench/bench_tick.py [--samples N]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from collections.abc import Callable

import numpy as np

from controller.device import load_default_device
from controller.fpvc import DEFAULT_PARAMS, desired_velocity
from controller.kinematics import actuator_velocities, forward, inverse, inverse_jacobian
from controller.loop import CommandLimits, limit_command
from controller.robot.base import RobotFlags
from controller.safety import SafetyInputs, SafetySupervisor
from controller.session import SafetyConfig
from controller.trajectory import DEFAULT_CIRCLE

PERIOD_S = 0.002


def percentiles(samples_ns: list[int]) -> tuple[float, float]:
    values = np.asarray(samples_ns, dtype=np.float64) / 1e3
    return float(np.percentile(values, 50)), float(np.percentile(values, 99))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=20000, help="ticks to time")
    args = parser.parse_args()
    n = args.samples

    device = load_default_device()
    geometry = device.geometry
    trajectory = DEFAULT_CIRCLE
    bounds = CommandLimits.for_device(device, PERIOD_S)
    supervisor = SafetySupervisor(device.limits, geometry, SafetyConfig(), PERIOD_S)
    inputs = SafetyInputs(flags=int(RobotFlags.ENABLED), session_active=True, running=True)

    # Pedal points slightly off a full turn of the circle, as the loop sees them.
    points = []
    for i in range(n):
        angle = 2.0 * math.pi * i / n
        radius = trajectory.radius_mm + 3.0 * math.sin(7.0 * angle)
        cx, cy, cz = trajectory.center
        points.append((cx, cy + radius * math.cos(angle), cz + radius * math.sin(angle)))
    lengths = [inverse(p, geometry) for p in points]
    forces = [30.0 * math.sin(4.0 * math.pi * i / n) + 0.3 * math.cos(i) for i in range(n)]

    state = {"command": (0.0, 0.0, 0.0)}

    def tick(i: int) -> None:
        pedal = forward(lengths[i], geometry)
        where = trajectory.locate(pedal)
        s = inputs
        s.tick = i
        s.time_s = s.now_s = s.timestamp_s = s.force_timestamp_s = i * PERIOD_S
        s.lengths_mm = lengths[i]
        s.mcf_n = s.mcf_filtered_n = forces[i]
        s.pedal_mm = pedal
        s.error_mm = where.signed_error_mm
        s.commanded_mm_s = s.velocities_mm_s = state["command"]
        supervisor.check(s)
        desired = desired_velocity(pedal, forces[i], trajectory, DEFAULT_PARAMS, "ccw")
        planned = actuator_velocities(pedal, desired.total_mm_s, geometry)
        state["command"], _ = limit_command(planned, state["command"], lengths[i], bounds)

    def supervise(i: int) -> object:
        s = inputs
        s.now_s = s.timestamp_s = s.force_timestamp_s = i * PERIOD_S
        s.mcf_n = s.mcf_filtered_n = forces[i]
        s.lengths_mm = lengths[i]
        return supervisor.check(s)

    parts: dict[str, Callable[[int], object]] = {
        "forward kinematics": lambda i: forward(lengths[i], geometry),
        "trajectory locate": lambda i: trajectory.locate(points[i]),
        "safety supervisor": supervise,
        "FPVC desired velocity": lambda i: desired_velocity(
            points[i], forces[i], trajectory, DEFAULT_PARAMS, "ccw"
        ),
        "inverse Jacobian (floats)": lambda i: actuator_velocities(
            points[i], (50.0, 30.0, 10.0), geometry
        ),
        "inverse Jacobian (numpy)": lambda i: (
            inverse_jacobian(points[i], geometry) @ np.array((50.0, 30.0, 10.0))
        ),
        "command limiter": lambda i: limit_command(
            (50.0, -30.0, 10.0), (49.0, -29.0, 10.0), lengths[i], bounds
        ),
        "whole tick (floats)": tick,
    }

    print(
        f"machine: {platform.platform()}, {platform.python_implementation()} "
        f"{platform.python_version()}, {os.cpu_count()} CPUs"
    )
    print(f"{n} ticks over one turn of the reference circle, T = {PERIOD_S * 1e3:g} ms")
    print(f"{'part':28s} {'p50 µs':>8s} {'p99 µs':>8s}")
    clock = time.perf_counter_ns
    for name, fn in parts.items():
        for i in range(min(n, 2000)):  # warm-up
            fn(i)
        samples: list[int] = []
        append = samples.append
        for i in range(n):
            start = clock()
            fn(i)
            append(clock() - start)
        p50, p99 = percentiles(samples)
        print(f"{name:28s} {p50:8.2f} {p99:8.2f}")


if __name__ == "__main__":
    main()
