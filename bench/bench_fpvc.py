"""Bench the FPVC planner: cost per call, and what the feed-forward does through a lag.

    .venv/bin/python bench/bench_fpvc.py [--calls 20000] [--lag-s 0.05] [--period-s 0.002]

Part 1 prints µs per ``desired_velocity`` call on the default circle and line (feed-forward off
and on, with and without a ``located`` from the tick).

Part 2 runs a pedal-on-actuators model: each actuator follows its velocity command through an
exact first-order lag (zero-order hold over the control period), the pedal comes from forward
kinematics of the default geometry, and the command is ``actuator_velocities`` of the planner's
total. It prints, for the paper's circle starts (±50 mm) under a constant force, the RMS
signed error over 4–8 s and its mean over 6–8 s without feed-forward, with it (Jacobian at the
pedal), and with it and the Jacobian at ``jacobian_point_mm``; and for the paper's line starts
the time to reach 10 % of the initial error (the paper reports 2.31–2.35 s). This is the
planner's own check of its feed-forward derivation, not the simulator's: ``SimRobot`` adds
acceleration limits, encoder resolution and a force sensor.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

from controller.fpvc import DEFAULT_PARAMS, FPVCParams, desired_velocity
from controller.kinematics import DEFAULT_GEOMETRY, Vec3, actuator_velocities, forward, inverse
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE, Trajectory


def _time_per_call_us(fn: Callable[[], object], calls: int, repeats: int = 5) -> float:
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, time.perf_counter() - start)
    return best / calls * 1e6


def bench_calls(calls: int) -> None:
    print(f"desired_velocity, µs per call (best of 5 × {calls} calls)")
    cases: list[tuple[str, Trajectory, Vec3, float]] = [
        ("circle", DEFAULT_CIRCLE, (0.0, -640.0, 590.0), 35.0),
        ("line", DEFAULT_LINE, (0.0, -700.0, 300.0), -35.0),
    ]
    ff = FPVCParams(feedforward=True)
    for name, trajectory, point, mcf_n in cases:
        located = trajectory.locate(point)
        for label, params in (("feed-forward off", DEFAULT_PARAMS), ("feed-forward on ", ff)):
            plain = _time_per_call_us(
                lambda t=trajectory, p=point, f=mcf_n, q=params: desired_velocity(
                    p, f, t, q, "ccw"
                ),
                calls,
            )
            reused = _time_per_call_us(
                lambda t=trajectory, p=point, f=mcf_n, q=params, loc=located: desired_velocity(
                    p, f, t, q, "ccw", located=loc
                ),
                calls,
            )
            print(f"  {name:6s} {label}: {plain:5.2f} µs   (with located: {reused:5.2f} µs)")


def _force_for_speed_n(speed_mm_s: float, params: FPVCParams) -> float:
    k_l, v_lm = params.k_l_mm_per_n_s, params.v_lm_mm_s
    if speed_mm_s <= v_lm:
        return params.f_i_n + speed_mm_s / k_l
    return params.f_i_n + speed_mm_s * speed_mm_s / (k_l * v_lm)


def simulate(
    trajectory: Trajectory,
    start: Vec3,
    mcf_n: float,
    params: FPVCParams,
    *,
    lag_s: float,
    period_s: float,
    duration_s: float,
    jacobian_lead: bool,
) -> list[float]:
    """Signed error per tick of the pedal-on-lagged-actuators model (see the module docstring)."""
    lengths = inverse(start, DEFAULT_GEOMETRY)
    velocities: Vec3 = (0.0, 0.0, 0.0)
    decay = math.exp(-period_s / lag_s)
    carry = lag_s * (1.0 - decay)
    errors = []
    for _ in range(round(duration_s / period_s)):
        point = forward(lengths, DEFAULT_GEOMETRY)
        located = trajectory.locate(point)
        errors.append(located.signed_error_mm)
        dv = desired_velocity(point, mcf_n, trajectory, params, "ccw", located=located)
        at = dv.jacobian_point_mm if jacobian_lead and dv.jacobian_point_mm else point
        u = actuator_velocities(at, dv.total_mm_s, DEFAULT_GEOMETRY)
        lengths = (
            lengths[0] + u[0] * period_s + (velocities[0] - u[0]) * carry,
            lengths[1] + u[1] * period_s + (velocities[1] - u[1]) * carry,
            lengths[2] + u[2] * period_s + (velocities[2] - u[2]) * carry,
        )
        velocities = (
            u[0] + (velocities[0] - u[0]) * decay,
            u[1] + (velocities[1] - u[1]) * decay,
            u[2] + (velocities[2] - u[2]) * decay,
        )
    return errors


def bench_feedforward(lag_s: float, period_s: float) -> None:
    lead_s = lag_s + period_s / 2.0
    print(
        f"\ncircle, lagged actuators (τ = {lag_s * 1e3:.0f} ms, T = {period_s * 1e3:.0f} ms, "
        f"lead {lead_s * 1e3:.0f} ms): signed error, mm (RMS over 4–8 s, mean over 6–8 s)"
    )
    ff = FPVCParams(feedforward=True, actuator_lag_s=lead_s)
    variants = (
        ("no feed-forward", DEFAULT_PARAMS, False),
        ("feed-forward, J at pedal", ff, False),
        ("feed-forward, J at lead pt", ff, True),
    )
    first = round(4.0 / period_s)
    for speed_mm_s in (84.0, 125.0):
        mcf_n = _force_for_speed_n(speed_mm_s, DEFAULT_PARAMS)
        for start in ((0.0, -670.0, 620.0), (0.0, -670.0, 520.0)):
            print(f"  {speed_mm_s:.0f} mm/s ({mcf_n:.1f} N), start z = {start[2]:.0f} mm:")
            for label, params, jacobian_lead in variants:
                errors = simulate(
                    DEFAULT_CIRCLE,
                    start,
                    mcf_n,
                    params,
                    lag_s=lag_s,
                    period_s=period_s,
                    duration_s=8.0,
                    jacobian_lead=jacobian_lead,
                )
                tail = errors[first:]
                settled = errors[round(6.0 / period_s) :]
                rms = math.sqrt(sum(e * e for e in tail) / len(tail))
                mean = sum(settled) / len(settled)
                print(f"    {label:28s} RMS {rms:5.2f}   mean {mean:+5.2f}")
    print("\nline, lagged actuators: time to 10 % of the initial error, s (paper: 2.31–2.35)")
    for start in ((0.0, -725.0, 400.0), (0.0, -720.0, 215.0)):
        print(f"  start {start}, e0 = {DEFAULT_LINE.signed_error(start):+.2f} mm:")
        for label, params, jacobian_lead in variants:
            errors = simulate(
                DEFAULT_LINE,
                start,
                25.0,
                params,
                lag_s=lag_s,
                period_s=period_s,
                duration_s=4.0,
                jacobian_lead=jacobian_lead,
            )
            k = next(i for i, e in enumerate(errors) if abs(e) <= 0.1 * abs(errors[0]))
            print(f"    {label:28s} {k * period_s:.3f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=20_000)
    parser.add_argument("--lag-s", type=float, default=0.05, help="actuator lag τ, s")
    parser.add_argument("--period-s", type=float, default=0.002, help="control period T, s")
    args = parser.parse_args()
    bench_calls(args.calls)
    bench_feedforward(args.lag_s, args.period_s)


if __name__ == "__main__":
    main()
