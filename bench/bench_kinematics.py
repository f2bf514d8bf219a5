"""Bench the kinematics: cost per call, and the workspace figures the device file cites.

    .venv/bin/python bench/bench_kinematics.py [--calls 20000] [--workspace]

Part 1 prints µs per call (best of 5 runs) of ``forward``, ``inverse``, ``actuator_velocities``
(the per-tick pair is ``forward`` + ``actuator_velocities``), ``inverse_jacobian`` and
``condition_number`` (numpy and float paths), and the trajectories' ``locate``, at points along
the default circle.

Part 2 (``--workspace``) prints, for both reference trajectories, the four paper starts with
their straight paths to the trajectory, and the bands up to 100 mm off each trajectory (in the
sagittal plane): the actuator length range, the smallest distance to the stroke ends, the
cond(J_i) range and the largest singular value of J_i (actuator mm/s per pedal mm/s), and the
actuator speed the device's pedal-speed cap can demand there.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable, Sequence

import numpy as np

from controller.device import load_default_device
from controller.kinematics import (
    DEFAULT_GEOMETRY,
    KinematicsError,
    Vec3,
    actuator_velocities,
    condition_number,
    forward,
    inverse,
    inverse_jacobian,
)
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE, Circle, Line


def _time_per_call_us(fn: Callable[[], object], calls: int, repeats: int = 5) -> float:
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, time.perf_counter() - start)
    return best / calls * 1e6


def bench_calls(calls: int) -> None:
    g = DEFAULT_GEOMETRY
    points = DEFAULT_CIRCLE.sample(64)
    lengths = [inverse(p, g) for p in points]
    velocity = (0.0, -60.0, 40.0)
    n = len(points)
    state = {"k": 0}

    def cycling(fn: Callable[[int], object]) -> Callable[[], object]:
        def call() -> object:
            k = state["k"] = (state["k"] + 1) % n
            return fn(k)

        return call

    rows = [
        ("forward(lengths)", cycling(lambda k: forward(lengths[k], g))),
        ("inverse(point)", cycling(lambda k: inverse(points[k], g))),
        (
            "actuator_velocities(point, v)",
            cycling(lambda k: actuator_velocities(points[k], velocity, g)),
        ),
        (
            "forward + actuator_velocities (tick)",
            cycling(lambda k: actuator_velocities(forward(lengths[k], g), velocity, g)),
        ),
        ("inverse_jacobian(point) [numpy]", cycling(lambda k: inverse_jacobian(points[k], g))),
        ("condition_number(point)", cycling(lambda k: condition_number(points[k], g))),
        (
            "np.linalg.cond(inverse_jacobian)",
            cycling(lambda k: np.linalg.cond(inverse_jacobian(points[k], g))),
        ),
        ("Circle.locate(point)", cycling(lambda k: DEFAULT_CIRCLE.locate(points[k]))),
        ("Line.locate(point)", cycling(lambda k: DEFAULT_LINE.locate(points[k]))),
    ]
    print(f"µs per call, best of 5 runs of {calls} calls:")
    for name, fn in rows:
        print(f"  {name:<40s} {_time_per_call_us(fn, calls):8.2f}")


def _band(trajectory: Circle | Line, offset_mm: float) -> list[Vec3]:
    if isinstance(trajectory, Circle):
        radius = trajectory.radius_mm + offset_mm
        _, cy, cz = trajectory.center
        return [
            (0.0, cy + radius * math.cos(a), cz + radius * math.sin(a))
            for a in np.linspace(0.0, 2.0 * math.pi, 720, endpoint=False)
        ]
    theta = math.radians(trajectory.inclination_deg)
    return [
        (x, y + offset_mm * math.sin(theta), z - offset_mm * math.cos(theta))
        for x, y, z in trajectory.sample(251)
    ]


def _report(name: str, points: Sequence[Vec3], pedal_cap_mm_s: float) -> None:
    g = DEFAULT_GEOMETRY
    lengths: list[Vec3] = []
    conds: list[float] = []
    sigmas: list[float] = []
    outside = 0
    for p in points:
        try:
            lengths.append(inverse(p, g))
        except KinematicsError:
            outside += 1
            continue
        conds.append(condition_number(p, g))
        sigmas.append(float(np.linalg.svd(inverse_jacobian(p, g), compute_uv=False)[0]))
    if not lengths:
        print(f"  {name:<34s} every point outside the stroke window")
        return
    array = np.array(lengths)
    margin = min(array.min() - g.stroke_min_mm, g.stroke_max_mm - array.max())
    skipped = f"  ({outside} of {len(points)} points outside the stroke)" if outside else ""
    print(
        f"  {name:<34s} lengths {array.min():6.1f}–{array.max():6.1f} mm  "
        f"margin {margin:5.1f} mm  cond {min(conds):5.3f}–{max(conds):5.3f}  "
        f"σmax {max(sigmas):5.3f} → {max(sigmas) * pedal_cap_mm_s:5.1f} mm/s{skipped}"
    )


def bench_workspace() -> None:
    limits = load_default_device().limits
    cap = limits.max_pedal_speed_mm_s
    print(
        f"workspace of the default geometry (stroke {DEFAULT_GEOMETRY.stroke_min_mm:g}–"
        f"{DEFAULT_GEOMETRY.stroke_max_mm:g} mm; actuator speed at the {cap:g} mm/s pedal cap, "
        f"device cap {limits.max_actuator_speed_mm_s:g} mm/s):"
    )
    _report("circle", DEFAULT_CIRCLE.sample(720), cap)
    _report("line segment", DEFAULT_LINE.sample(251), cap)
    starts: list[tuple[Vec3, Circle | Line]] = [
        ((0.0, -670.0, 620.0), DEFAULT_CIRCLE),
        ((0.0, -670.0, 520.0), DEFAULT_CIRCLE),
        ((0.0, -725.0, 400.0), DEFAULT_LINE),
        ((0.0, -720.0, 215.0), DEFAULT_LINE),
    ]
    for start, path in starts:
        target = path.closest_point(start)
        segment = [
            tuple(s + t * (e - s) for s, e in zip(start, target, strict=True))
            for t in np.linspace(0.0, 1.0, 51)
        ]
        label = f"start {start[1]:g}, {start[2]:g} ({path.signed_error(start):+.2f} mm)"
        _report(label, segment, cap)  # type: ignore[arg-type]
    for offset in (-100.0, -50.0, 50.0, 100.0):
        _report(f"circle {offset:+.0f} mm", _band(DEFAULT_CIRCLE, offset), cap)
    for offset in (-100.0, -50.0, 50.0, 100.0):
        _report(f"line {offset:+.0f} mm (+ below)", _band(DEFAULT_LINE, offset), cap)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=20000, help="calls per timing run")
    parser.add_argument("--workspace", action="store_true", help="also print the workspace figures")
    args = parser.parse_args()
    bench_calls(args.calls)
    if args.workspace:
        bench_workspace()


if __name__ == "__main__":
    main()
