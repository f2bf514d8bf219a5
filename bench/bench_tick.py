"""Per-tick compute time of the control loop's pure core, in µs (p50 / p99): pure vs compiled.

One tick's work without the robot and the event loop, in the call forms ``ControlLoop._tick``
uses today: forward kinematics with the joint angles (``forward_angles``), one ``locate`` of
the pedal on the path, the Kalman-filtered MCF, the safety supervisor, the plan stage in one
compiled call (``plan_command.active_command``: FPVC planning with the located point handed
on, the pedal-speed cap and the inverse Jacobian from the forward kinematics' angles) and the
command limiter, over a full turn of the reference circle with a
realistic force. Each part is timed on its own and the sum as one pass; the numpy form of the
inverse Jacobian is timed beside it to show why the hot path stays in plain floats.

The same measurement runs twice, each in a process of its own: once on the core's Python
sources (``HELRR_PURE_CORE=1``) and once on the compiled build (``scripts/build_core.py``;
without a build, that column says so and repeats the sources).

    .venv/bin/python bench/bench_tick.py [--samples N]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable

PERIOD_S = 0.002


def measure(n: int) -> dict[str, object]:
    """Time every part in this process; returns {"core": ..., "parts": {name: [p50, p99]}}."""
    import numpy as np  # noqa: PLC0415 - only the measuring child imports the controller

    from controller import core  # noqa: PLC0415
    from controller.device import load_default_device  # noqa: PLC0415
    from controller.fpvc import DEFAULT_PARAMS, plan_velocity  # noqa: PLC0415
    from controller.kalman import ScalarKalman  # noqa: PLC0415
    from controller.kinematics import (  # noqa: PLC0415
        actuator_velocities,
        forward_angles,
        inverse,
        inverse_jacobian,
    )
    from controller.limiter import CommandLimits, limit_command  # noqa: PLC0415
    from controller.plan_command import active_command  # noqa: PLC0415
    from controller.robot.base import RobotFlags  # noqa: PLC0415
    from controller.safety import SafetyInputs, SafetySupervisor  # noqa: PLC0415
    from controller.session import SafetyConfig  # noqa: PLC0415
    from controller.trajectory import DEFAULT_CIRCLE  # noqa: PLC0415

    device = load_default_device()
    geometry = device.geometry
    trajectory = DEFAULT_CIRCLE
    bounds = CommandLimits.for_device(device, PERIOD_S)
    supervisor = SafetySupervisor(device.limits, geometry, SafetyConfig(), PERIOD_S)
    inputs = SafetyInputs(flags=int(RobotFlags.ENABLED), session_active=True, running=True)
    kalman = ScalarKalman()
    cap = device.limits.max_pedal_speed_mm_s

    # Pedal points slightly off a full turn of the circle, as the loop sees them.
    points = []
    for i in range(n):
        angle = 2.0 * math.pi * i / n
        radius = trajectory.radius_mm + 3.0 * math.sin(7.0 * angle)
        cx, cy, cz = trajectory.center
        points.append((cx, cy + radius * math.cos(angle), cz + radius * math.sin(angle)))
    lengths = [inverse(p, geometry) for p in points]
    forces = [30.0 * math.sin(4.0 * math.pi * i / n) + 0.3 * math.cos(i) for i in range(n)]
    fk = [forward_angles(lengths_i, geometry) for lengths_i in lengths]
    located = [trajectory.locate(p) for p in points]

    state = {"command": (0.0, 0.0, 0.0)}

    def tick(i: int) -> None:
        lengths_i = lengths[i]
        pedal, angles = forward_angles(lengths_i, geometry)
        where = trajectory.locate(pedal)
        filtered = kalman.update(forces[i])
        s = inputs
        s.tick = i
        s.time_s = s.now_s = s.timestamp_s = s.force_timestamp_s = i * PERIOD_S
        s.lengths_mm = lengths_i
        s.mcf_n = forces[i]
        s.mcf_filtered_n = filtered
        s.pedal_mm = pedal
        s.error_mm = where.signed_error_mm
        s.commanded_mm_s = s.velocities_mm_s = state["command"]
        supervisor.check(s)
        planned, _, _ = active_command(
            pedal, angles, filtered, trajectory, DEFAULT_PARAMS, "ccw", where, geometry, cap, None
        )
        state["command"], _ = limit_command(planned, state["command"], lengths_i, bounds)

    def supervise(i: int) -> object:
        s = inputs
        s.now_s = s.timestamp_s = s.force_timestamp_s = i * PERIOD_S
        s.mcf_n = s.mcf_filtered_n = forces[i]
        s.lengths_mm = lengths[i]
        return supervisor.check(s)

    def plan_stage(i: int) -> object:
        pedal, angles = fk[i]
        return active_command(
            pedal, angles, forces[i], trajectory, DEFAULT_PARAMS, "ccw", located[i], geometry,
            cap, None,
        )  # fmt: skip

    parts: dict[str, Callable[[int], object]] = {
        "forward kinematics + angles": lambda i: forward_angles(lengths[i], geometry),
        "trajectory locate": lambda i: trajectory.locate(points[i]),
        "Kalman MCF filter": lambda i: kalman.update(forces[i]),
        "safety supervisor": supervise,
        "FPVC plan (located)": lambda i: plan_velocity(
            fk[i][0], forces[i], trajectory, DEFAULT_PARAMS, "ccw", located=located[i]
        ),
        "plan stage (active_command)": plan_stage,
        "inverse Jacobian (angles)": lambda i: actuator_velocities(
            fk[i][0], (50.0, 30.0, 10.0), geometry, fk[i][1]
        ),
        "inverse Jacobian (numpy)": lambda i: (
            inverse_jacobian(points[i], geometry) @ np.array((50.0, 30.0, 10.0))
        ),
        "command limiter": lambda i: limit_command(
            (50.0, -30.0, 10.0), (49.0, -29.0, 10.0), lengths[i], bounds
        ),
        "whole tick (floats)": tick,
    }
    clock = time.perf_counter_ns
    results: dict[str, list[float]] = {}
    for name, fn in parts.items():
        for i in range(min(n, 2000)):  # warm-up
            fn(i)
        samples: list[int] = []
        append = samples.append
        for i in range(n):
            start = clock()
            fn(i)
            append(clock() - start)
        values = np.asarray(samples, dtype=np.float64) / 1e3
        results[name] = [float(np.percentile(values, 50)), float(np.percentile(values, 99))]
    return {"core": core.describe(), "parts": results}


def run_child(samples: int, pure: bool) -> dict[str, object]:
    env = {k: v for k, v in os.environ.items() if k != "HELRR_PURE_CORE"}
    if pure:
        env["HELRR_PURE_CORE"] = "1"
    result = subprocess.run(
        [sys.executable, __file__, "--samples", str(samples), "--child"],
        env=env, capture_output=True, text=True, check=True,
    )  # fmt: skip
    data: dict[str, object] = json.loads(result.stdout)
    return data


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=20000, help="ticks to time")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args.samples)))
        return
    print(
        f"machine: {platform.platform()}, {platform.python_implementation()} "
        f"{platform.python_version()}, {os.cpu_count()} CPUs, load average "
        + ", ".join(f"{x:.2f}" for x in os.getloadavg())
    )
    pure = run_child(args.samples, pure=True)
    built = run_child(args.samples, pure=False)
    print(f"{args.samples} ticks over one turn of the reference circle, T = {PERIOD_S * 1e3:g} ms")
    print(f"pure: {pure['core']}; compiled: {built['core']}")
    print(f"{'part':28s} {'pure p50':>9s} {'p99':>7s} | {'compiled p50':>12s} {'p99':>7s} | "
          f"{'speed-up':>8s}")  # fmt: skip
    pure_parts = pure["parts"]
    built_parts = built["parts"]
    assert isinstance(pure_parts, dict) and isinstance(built_parts, dict)
    for name, (p50, p99) in pure_parts.items():
        c50, c99 = built_parts[name]
        print(f"{name:28s} {p50:9.2f} {p99:7.2f} | {c50:12.2f} {c99:7.2f} | {p50 / c50:7.1f}×")
    print("(µs per call; load average after: "
          + ", ".join(f"{x:.2f}" for x in os.getloadavg()) + ")")  # fmt: skip


if __name__ == "__main__":
    main()
