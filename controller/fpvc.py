"""The FPVC planner: desired pedal velocity from position and contact force (paper §2.3).

V_d = V_n + V_t (+ V_ff, off by default), all in {O-XYZ}, mm/s.

**Normal velocity** (Eq. 12): V_n = k_n·(P₂ − P₁), of magnitude k_n·d toward the closest point
P₂ of the reference trajectory.

**Tangential velocity** (Eqs. 13–20), along the unit tangent of the trajectory, of speed::

    |V_t| = 0                              |F| ≤ F_i
            k_l (|F| − F_i)                F_i < |F| ≤ F_b,   F_b = F_i + V_lm / k_l
            √(k_l V_lm (|F| − F_i))        |F| > F_b

capped at ``v_max_mm_s``. The curve is continuous at F_b (both pieces give V_lm there) and the
parabola's slope there is k_l/2 (Eq. 18). The direction: MOTomed (circle) follows the session's
``direction`` ("ccw" = +tangent, counter-clockwise seen from +X, "cw" = −tangent) whatever the
force's sign; CPM (line) follows the force's sign (push → forward +d, pull → back −d) and stops
at the segment ends [0, length_mm] along d, while motion back inside is always allowed. Near an
end the speed toward it is limited to ``remaining_mm / end_approach_s`` (a first-order approach,
time constant ``end_approach_s``), so the pedal brakes smoothly instead of stepping to zero and
coasting past the end on the actuators' lag; ``end_approach_s = 0`` stops hard at the end.

**Speed cap.** ``v_max_mm_s`` caps |V_t| (Eq. 20) and also the total |V_d|: when the sum exceeds
it, the whole vector — normal, tangential and feed-forward parts alike — is scaled down, keeping
its direction, so a pedal far from the path slows along the path while it returns instead of
being clipped in a direction that leaves the path. The reported components are the scaled ones
(``total = normal + tangential + feedforward`` always holds) and ``cap_scale`` tells by how much.
The device's hard limits (actuator speed, acceleration, stroke) stay with the command limiter.

**Feed-forward (beyond the paper; ``feedforward = False`` by default).** The actuators follow
their velocity command through a first-order lag, τ·v̇_r = u − v_r (τ ≈ 50 ms in our
simulator). Along a circle of radius R at speed v the desired velocity turns at v/R, so the
realised velocity lags it by the angle v·τ/R and points outward: the pedal drifts outward at
≈ v²τ/R, and the normal loop settles where k_n·e = v²τ/R, an outward error e = v²τ/(k_n R)
(84 mm/s, 50 ms, 100 mm, 1 s⁻¹: ≈ 3.5 mm). The exact inverse of the lag is the lead
u = V_d + τ·dV_d/dt, with dV_d/dt taken along the motion the planner asks for (ṗ = V_d):

- tangential part, V_t = v_t·t̂(p): dt̂/dt = v_t·κ, where κ = dt̂/ds is the curvature vector of
  the tangent field at the pedal (magnitude 1/ρ, pointing to the centre, ρ the pedal's distance
  from the circle's axis; zero for a line). Term: **τ·v_t²·κ**, centripetal, of magnitude
  v²τ/ρ (= v²τ/R on the circle). κ is evaluated by a central difference of
  ``trajectory.tangent`` over ±0.1 mm along the tangent, so any trajectory works; on a circle
  of radius ρ that difference is short by (0.1 mm / ρ)²/2, 5·10⁻⁷ relative at 100 mm.
- normal part, V_n = k_n·(c(p) − p): dV_n/dt = k_n·(∂c/∂p − I)·V_d. The closest point does not
  move when the pedal moves along the normal, and moves at R/ρ = 1 − e·|κ| of the pedal's
  speed along the tangent (e the signed error, positive outside). Term: **τ·k_n·(−e·|κ|·V_t −
  V_n)**: the first part is a small tangential correction, the second slows the normal command
  so that the realised approach decays at the designed rate k_n (without it the lagged loop's
  slow pole sits at ≈ −k_n·(1 + k_n·τ)); from rest the approach starts τ late, since the
  actuators first have to reach speed. Set ``feedforward_normal = False`` to keep only the
  curvature term.
- the change of |V_t| with the force (τ·dv_t/dt along t̂) is left out on purpose: it needs the
  derivative of the measured force, which amplifies its noise, and its error lies along the
  path, where it shifts the phase a little but makes no path error.

Tuning: ``actuator_lag_s`` is the lead time, the actuators' lag plus half the control period
(a zero-order hold delays a sampled command by T/2 on average; 50 ms + 1 ms at 500 Hz). Because
the lag acts on each actuator's velocity, not on the pedal's, the lead leaves a second-order
error τ·J⁻¹·J̇·V_d from the change of the Jacobian along the motion. ``jacobian_point_mm`` of
the result (p + τ·V_d with the feed-forward on, p otherwise) is where the loop should evaluate
the inverse Jacobian to cancel it too, since J(p + τ·V_d)·V ≈ J·V + τ·J̇·V.

Measured by ``bench/bench_fpvc.py`` in a pedal-on-actuators model (an exact first-order lag of
τ = 50 ms on each actuator's velocity, T = 2 ms, default geometry, the circle of DESIGN.md §5
from its +50 mm start, constant force, lead time 51 ms): the RMS error over 4–8 s is 3.9 mm
without feed-forward at 84 mm/s (7.6 mm at 125 mm/s), 0.56 mm (1.06 mm) with it and the
Jacobian at the pedal, 0.33 mm (0.34 mm) with the Jacobian at ``jacobian_point_mm``, where
what is left is the normal loop's own e^(−k_n t) transient (50 mm·e⁻⁴ ≈ 0.9 mm at 4 s): the
mean error over 6–8 s falls from +4.0 mm (+6.8 mm) to +0.06 mm (+0.08 mm).

Hot path: everything runs every control tick in plain floats (no numpy), with one
``trajectory.locate`` (none if the tick passes its own ``located``) and, with the feed-forward
on, two ``trajectory.tangent`` calls. Non-finite input raises :class:`PlannerError`: the safety
supervisor checks finiteness before the planner runs, so reaching it is a programming error,
never a NaN command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final, Literal, NamedTuple

# The parameters are a pydantic model, which mypyc cannot compile: they live beside the planner
# (controller.fpvc_params) and are re-exported here.
from controller.fpvc_params import (
    DEFAULT_PARAMS,
    MAX_K_N_PER_S,
    PAPER_LITERAL_PARAMS,
    PRESETS,
    FPVCParams,
)
from controller.kinematics import Vec3

if TYPE_CHECKING:
    from controller.trajectory import PathPoint, Trajectory

__all__ = [
    "DEFAULT_PARAMS",
    "MAX_K_N_PER_S",
    "PAPER_LITERAL_PARAMS",
    "PRESETS",
    "CPMShuttle",
    "DesiredVelocity",
    "Direction",
    "FPVCParams",
    "PlannedVelocity",
    "PlannerError",
    "assisted_tangential_speed",
    "desired_velocity",
    "feedforward_velocity",
    "linear_threshold_n",
    "next_cpm_heading",
    "normal_velocity",
    "passive_velocity",
    "plan_assisted_velocity",
    "plan_passive_velocity",
    "plan_velocity",
    "tangential_speed",
]

Direction = Literal["ccw", "cw"]
"""MOTomed direction seen from +X: "ccw" turns +Y toward +Z (the trajectory's +tangent)."""

_CURVATURE_STEP_MM: Final = 0.1
# Not Final: mypyc (1.20) loses a Final tuple of floats ("value for final name was not set").
_ZERO: Vec3 = (0.0, 0.0, 0.0)


class PlannerError(ValueError):
    """The planner was given a non-finite or invalid value (a programming error upstream)."""


def linear_threshold_n(params: FPVCParams) -> float:
    """F_b = F_i + V_lm / k_l (Eq. 15), N: where the linear segment meets the parabola."""
    return params.f_i_n + params.v_lm_mm_s / params.k_l_mm_per_n_s


def tangential_speed(mcf_n: float, params: FPVCParams) -> float:
    """Tangential speed |V_t| for a contact force (Eq. 20 on |MCF|, capped), mm/s.

    Inputs: MCF in N (either sign), the parameters. Output: speed ≥ 0 in mm/s, at most
    ``params.v_max_mm_s``. Raises :class:`PlannerError` if the force is not finite.
    """
    if mcf_n - mcf_n != 0.0:  # NaN or infinite
        raise PlannerError(f"mcf_n must be finite (N), got {mcf_n!r}")
    excess_n = (mcf_n if mcf_n >= 0.0 else -mcf_n) - params.f_i_n
    if excess_n <= 0.0:
        return 0.0
    k_l = params.k_l_mm_per_n_s
    speed = k_l * excess_n
    if speed > params.v_lm_mm_s:  # |F| > F_b, without dividing by k_l
        speed = math.sqrt(k_l * params.v_lm_mm_s * excess_n)
    cap = params.v_max_mm_s
    return speed if speed <= cap else cap


def normal_velocity(point: Vec3, trajectory: Trajectory, params: FPVCParams) -> Vec3:
    """V_n = k_n·(closest − point) (Eq. 12), mm/s in {O-XYZ}; ``point`` in mm."""
    cx, cy, cz = trajectory.closest_point(point)
    k_n = params.k_n_per_s
    return (k_n * (cx - point[0]), k_n * (cy - point[1]), k_n * (cz - point[2]))


@dataclass(frozen=True, slots=True)
class DesiredVelocity:
    """One planner output, mm/s in {O-XYZ}.

    ``total_mm_s = normal_mm_s + tangential_mm_s + feedforward_mm_s``, after the speed cap
    (``cap_scale`` ≤ 1 is the factor it applied). ``v_n_mm_s`` is |normal| (≥ 0),
    ``v_t_mm_s`` the tangential velocity signed along the trajectory's +tangent.
    ``jacobian_point_mm`` is where to evaluate the inverse Jacobian (mm): the planner sets it to
    the pedal itself, or with the feed-forward on, to the point a lead time ahead (see the
    module docstring); ``None`` (hand-built values) means the pedal itself.
    """

    normal_mm_s: Vec3
    tangential_mm_s: Vec3
    total_mm_s: Vec3
    v_n_mm_s: float
    v_t_mm_s: float
    feedforward_mm_s: Vec3 = _ZERO
    cap_scale: float = 1.0
    jacobian_point_mm: Vec3 | None = None


class PlannedVelocity(NamedTuple):
    """The planner's output as the control loop uses it, mm/s in {O-XYZ} (a tuple: no dataclass
    per tick). Fields as in ``DesiredVelocity``: ``total_mm_s`` after the speed cap, its
    tangential part ``tangential_mm_s``, ``v_n_mm_s`` = |normal part|, ``v_t_mm_s`` signed
    along +tangent, and ``jacobian_point_mm`` (mm) where to evaluate the inverse Jacobian (the
    pedal point object itself with the feed-forward off)."""

    total_mm_s: Vec3
    tangential_mm_s: Vec3
    v_n_mm_s: float
    v_t_mm_s: float
    jacobian_point_mm: Vec3


def _check_point(point: Vec3) -> None:
    x, y, z = point
    total = x + y + z
    if total - total != 0.0 and not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise PlannerError(f"point must be finite (mm), got {point!r}")


def _curvature_vector(point: Vec3, tangent: Vec3, trajectory: Trajectory) -> Vec3:
    """dt̂/ds of the trajectory's tangent field at ``point`` (1/mm), by central difference."""
    if trajectory.kind == "line":
        return _ZERO
    h = _CURVATURE_STEP_MM
    px, py, pz = point
    tx, ty, tz = tangent
    ax, ay, az = trajectory.tangent((px + h * tx, py + h * ty, pz + h * tz))
    bx, by, bz = trajectory.tangent((px - h * tx, py - h * ty, pz - h * tz))
    inv = 0.5 / h
    return ((ax - bx) * inv, (ay - by) * inv, (az - bz) * inv)


def feedforward_velocity(
    point: Vec3,
    trajectory: Trajectory,
    v_t_mm_s: float,
    normal_mm_s: Vec3,
    params: FPVCParams,
    *,
    located: PathPoint | None = None,
) -> Vec3:
    """The lag-compensating lead τ·dV_d/dt (module docstring), mm/s in {O-XYZ}.

    Inputs: pedal point (mm); the tangential velocity signed along +tangent and the normal
    velocity (mm/s) the planner commands there; the parameters (``actuator_lag_s``,
    ``k_n_per_s``, ``feedforward_normal``); optionally ``trajectory.locate(point)`` if the
    caller has it. Output: the feed-forward velocity, computed whether or not
    ``params.feedforward`` is set (the planner adds it only when it is).
    """
    if located is None:
        located = trajectory.locate(point)
    tangent = located.tangent
    tau_s = params.actuator_lag_s
    kx, ky, kz = _curvature_vector(point, tangent, trajectory)
    centripetal = tau_s * v_t_mm_s * v_t_mm_s
    fx, fy, fz = centripetal * kx, centripetal * ky, centripetal * kz
    if params.feedforward_normal:
        nx, ny, nz = normal_mm_s
        # The closest point moves at R/ρ = 1 − e·|κ| of the pedal's tangential speed.
        kappa_per_mm = math.sqrt(kx * kx + ky * ky + kz * kz)
        along = -located.signed_error_mm * kappa_per_mm * v_t_mm_s
        tx, ty, tz = tangent
        g = tau_s * params.k_n_per_s
        fx += g * (along * tx - nx)
        fy += g * (along * ty - ny)
        fz += g * (along * tz - nz)
    return (fx, fy, fz)


_Parts = tuple[
    float, float, float, float, float, float, float, float, float, float, float, float, float, float
]
"""normal (3), tangential (3), feed-forward (3), total (3), v_t, cap scale — after the cap."""


def _compose_parts(
    point: Vec3,
    trajectory: Trajectory,
    located: PathPoint,
    v_t_mm_s: float,
    params: FPVCParams,
) -> _Parts:
    px, py, pz = point
    cx, cy, cz = located.closest_mm
    tx, ty, tz = located.tangent
    if v_t_mm_s == 0.0:
        v_t_mm_s = 0.0  # −1·0.0 is −0.0, which would reach telemetry and CSV exports as "-0.0"
    k_n = params.k_n_per_s
    nx, ny, nz = k_n * (cx - px), k_n * (cy - py), k_n * (cz - pz)
    sx, sy, sz = v_t_mm_s * tx, v_t_mm_s * ty, v_t_mm_s * tz
    if params.feedforward:
        fx, fy, fz = feedforward_velocity(
            point, trajectory, v_t_mm_s, (nx, ny, nz), params, located=located
        )
    else:
        fx = fy = fz = 0.0
    vx, vy, vz = nx + sx + fx, ny + sy + fy, nz + sz + fz
    speed = math.sqrt(vx * vx + vy * vy + vz * vz)
    if speed - speed != 0.0:
        raise PlannerError(
            f"desired velocity is not finite at point {point!r} (trajectory {trajectory.kind})"
        )
    scale = 1.0
    if speed > params.v_max_mm_s:
        scale = params.v_max_mm_s / speed
        nx, ny, nz = scale * nx, scale * ny, scale * nz
        sx, sy, sz = scale * sx, scale * sy, scale * sz
        fx, fy, fz = scale * fx, scale * fy, scale * fz
        vx, vy, vz = scale * vx, scale * vy, scale * vz
        v_t_mm_s *= scale
    return (nx, ny, nz, sx, sy, sz, fx, fy, fz, vx, vy, vz, v_t_mm_s, scale)


def _jacobian_point(point: Vec3, vx: float, vy: float, vz: float, params: FPVCParams) -> Vec3:
    if params.feedforward:
        tau_s = params.actuator_lag_s
        return (point[0] + tau_s * vx, point[1] + tau_s * vy, point[2] + tau_s * vz)
    return point


def _compose(
    point: Vec3,
    trajectory: Trajectory,
    located: PathPoint,
    v_t_mm_s: float,
    params: FPVCParams,
) -> DesiredVelocity:
    nx, ny, nz, sx, sy, sz, fx, fy, fz, vx, vy, vz, v_t, scale = _compose_parts(
        point, trajectory, located, v_t_mm_s, params
    )
    return DesiredVelocity(
        normal_mm_s=(nx, ny, nz),
        tangential_mm_s=(sx, sy, sz),
        total_mm_s=(vx, vy, vz),
        v_n_mm_s=math.sqrt(nx * nx + ny * ny + nz * nz),
        v_t_mm_s=v_t,
        feedforward_mm_s=(fx, fy, fz),
        cap_scale=scale,
        jacobian_point_mm=_jacobian_point(point, vx, vy, vz, params),
    )


def _planned(
    point: Vec3,
    trajectory: Trajectory,
    located: PathPoint,
    v_t_mm_s: float,
    params: FPVCParams,
) -> PlannedVelocity:
    if params.feedforward:
        nx, ny, nz, sx, sy, sz, _, _, _, vx, vy, vz, v_t, _ = _compose_parts(
            point, trajectory, located, v_t_mm_s, params
        )
        v_n = math.sqrt(nx * nx + ny * ny + nz * nz)
        at = _jacobian_point(point, vx, vy, vz, params)
        return tuple.__new__(PlannedVelocity, ((vx, vy, vz), (sx, sy, sz), v_n, v_t, at))
    # Without the feed-forward (the default), _compose_parts written out for the hot path:
    # the same sums in the same order.
    px, py, pz = point
    cx, cy, cz = located.closest_mm
    tx, ty, tz = located.tangent
    if v_t_mm_s == 0.0:
        v_t_mm_s = 0.0  # no −0.0 (see _compose_parts)
    k_n = params.k_n_per_s
    nx, ny, nz = k_n * (cx - px), k_n * (cy - py), k_n * (cz - pz)
    sx, sy, sz = v_t_mm_s * tx, v_t_mm_s * ty, v_t_mm_s * tz
    vx, vy, vz = nx + sx + 0.0, ny + sy + 0.0, nz + sz + 0.0
    speed_sq = vx * vx + vy * vy + vz * vz
    if speed_sq - speed_sq != 0.0:
        raise PlannerError(
            f"desired velocity is not finite at point {point!r} (trajectory {trajectory.kind})"
        )
    cap = params.v_max_mm_s
    if speed_sq > cap * cap:
        scale = cap / math.sqrt(speed_sq)
        nx, ny, nz = scale * nx, scale * ny, scale * nz
        sx, sy, sz = scale * sx, scale * sy, scale * sz
        vx, vy, vz = scale * vx, scale * vy, scale * vz
        v_t_mm_s *= scale
    # tuple.__new__, not PlannedVelocity(...): a NamedTuple's own __new__ is interpreted Python.
    v_n = math.sqrt(nx * nx + ny * ny + nz * nz)
    return tuple.__new__(PlannedVelocity, ((vx, vy, vz), (sx, sy, sz), v_n, v_t_mm_s, point))


def _limit_at_ends(
    along_mm: float, length_mm: float, heading: float, speed_mm_s: float, params: FPVCParams
) -> float:
    """Speed along ``heading`` (±1 along +d) allowed on the segment [0, length_mm], mm/s."""
    remaining_mm = length_mm - along_mm if heading > 0.0 else along_mm
    if remaining_mm <= 0.0:
        return 0.0
    if params.end_approach_s > 0.0:
        return min(speed_mm_s, remaining_mm / params.end_approach_s)
    return speed_mm_s


_CIRCLE_SIGNS: Final[dict[str, float]] = {"ccw": 1.0, "cw": -1.0}


def _circle_sign(direction: str) -> float:
    sign = _CIRCLE_SIGNS.get(direction)
    if sign is None:
        raise PlannerError(f"direction must be 'ccw' or 'cw', got {direction!r}")
    return sign


def _active_v_t(  # noqa: PLR0917 - private, on the hot path: positional is the cheaper call
    point: Vec3,
    mcf_n: float,
    trajectory: Trajectory,
    params: FPVCParams,
    direction: Direction,
    located: PathPoint | None,
) -> tuple[float, PathPoint]:
    x, y, z = point
    total = x + y + z
    if total - total != 0.0:
        _check_point(point)
    speed = tangential_speed(mcf_n, params)
    if located is None:
        located = trajectory.locate(point)
    kind = trajectory.kind
    if kind == "circle":
        sign = _CIRCLE_SIGNS.get(direction)
        v_t = (sign if sign is not None else _circle_sign(direction)) * speed
    elif kind == "line":
        heading = 1.0 if mcf_n > 0.0 else -1.0
        if speed > 0.0:
            speed = _limit_at_ends(located.along_mm, trajectory.length_mm, heading, speed, params)
        v_t = heading * speed
    else:
        raise PlannerError(f"unknown trajectory kind {kind!r}")
    return v_t, located


def desired_velocity(
    point: Vec3,
    mcf_n: float,
    trajectory: Trajectory,
    params: FPVCParams,
    direction: Direction = "ccw",
    *,
    located: PathPoint | None = None,
) -> DesiredVelocity:
    """FPVC desired pedal velocity V_d = V_n + V_t (+ feed-forward), mm/s in {O-XYZ}.

    Inputs: pedal point (mm), filtered contact force (N, + = push), the trajectory, the
    parameters and, for a circle (MOTomed), the session's direction; a line (CPM) takes its
    direction from the force's sign and ignores ``direction``. ``located`` may pass
    ``trajectory.locate(point)`` when the tick already has it, to save the projection.
    Raises :class:`PlannerError` on non-finite input or an unknown direction or trajectory
    kind, and the trajectory's ``TrajectoryError`` where the path is undefined (the circle's
    axis).
    """
    v_t, located = _active_v_t(point, mcf_n, trajectory, params, direction, located)
    return _compose(point, trajectory, located, v_t, params)


def plan_velocity(
    point: Vec3,
    mcf_n: float,
    trajectory: Trajectory,
    params: FPVCParams,
    direction: Direction = "ccw",
    *,
    located: PathPoint | None = None,
) -> PlannedVelocity:
    """``desired_velocity`` as the control loop needs it, in a ``PlannedVelocity`` tuple (the
    same numbers; no dataclass per tick). Inputs, units and errors as ``desired_velocity``."""
    v_t, located = _active_v_t(point, mcf_n, trajectory, params, direction, located)
    return _planned(point, trajectory, located, v_t, params)


def assisted_tangential_speed(v_t_mm_s: float, min_speed_mm_s: float, heading: float) -> float:
    """Active-assisted training: FPVC's tangential velocity raised to at least the minimum
    assisting speed, so the pedal never stalls below it (mm/s, signed along +tangent).

    A patient fast enough keeps FPVC's own speed (|v_t| ≥ ``min_speed_mm_s``: unchanged); a
    slower push moving the pedal is raised to the minimum in its own direction; no push at all
    (v_t = 0) moves the pedal at the minimum along ``heading`` (±1 along +tangent: the
    MOTomed direction's sign, or the CPM shuttle's heading).
    """
    if v_t_mm_s >= min_speed_mm_s or v_t_mm_s <= -min_speed_mm_s:
        return v_t_mm_s
    if v_t_mm_s > 0.0:
        return min_speed_mm_s
    if v_t_mm_s < 0.0:
        return -min_speed_mm_s
    return heading * min_speed_mm_s


def plan_assisted_velocity(  # noqa: PLR0917 - the loop's hot path: positional is the cheaper call
    point: Vec3,
    mcf_n: float,
    trajectory: Trajectory,
    params: FPVCParams,
    direction: Direction,
    min_speed_mm_s: float,
    *,
    cpm_heading: int = 1,
    located: PathPoint | None = None,
) -> PlannedVelocity:
    """Active-assisted: ``plan_velocity`` with its tangential speed raised to at least
    ``min_speed_mm_s`` (capped at ``params.v_max_mm_s``) by :func:`assisted_tangential_speed`.

    The direction of travel without a push: a circle's ``direction``; a line's
    ``cpm_heading`` (±1, kept by the caller's :class:`CPMShuttle`), where the raised speed
    still brakes at the segment's ends as FPVC's does. The normal velocity is FPVC's.
    Raises what ``plan_velocity`` raises.
    """
    v_t, located = _active_v_t(point, mcf_n, trajectory, params, direction, located)
    floor = min_speed_mm_s if min_speed_mm_s <= params.v_max_mm_s else params.v_max_mm_s
    if trajectory.kind == "line":
        assisted = assisted_tangential_speed(v_t, floor, 1.0 if cpm_heading > 0 else -1.0)
        if assisted != v_t:
            sign = 1.0 if assisted > 0.0 else -1.0
            assisted = sign * _limit_at_ends(
                located.along_mm, trajectory.length_mm, sign, sign * assisted, params
            )
    else:
        assisted = assisted_tangential_speed(v_t, floor, _circle_sign(direction))
    return _planned(point, trajectory, located, assisted, params)


def _passive_v_t(
    point: Vec3,
    trajectory: Trajectory,
    speed_mm_s: float,
    direction: Direction,
    params: FPVCParams,
    *,
    cpm_heading: int,
    located: PathPoint | None,
) -> tuple[float, PathPoint]:
    _check_point(point)
    if not (math.isfinite(speed_mm_s) and speed_mm_s >= 0.0):
        raise PlannerError(f"speed_mm_s must be a finite number ≥ 0 (mm/s), got {speed_mm_s!r}")
    speed = min(speed_mm_s, params.v_max_mm_s)
    if located is None:
        located = trajectory.locate(point)
    kind = trajectory.kind
    if kind == "circle":
        v_t = _circle_sign(direction) * speed
    elif kind == "line":
        if cpm_heading not in (1, -1):
            raise PlannerError(f"cpm_heading must be +1 or -1, got {cpm_heading!r}")
        heading = float(cpm_heading)
        v_t = heading * _limit_at_ends(
            located.along_mm, trajectory.length_mm, heading, speed, params
        )
    else:
        raise PlannerError(f"unknown trajectory kind {kind!r}")
    return v_t, located


def passive_velocity(
    point: Vec3,
    trajectory: Trajectory,
    speed_mm_s: float,
    direction: Direction,
    params: FPVCParams,
    *,
    cpm_heading: int = 1,
    located: PathPoint | None = None,
) -> DesiredVelocity:
    """Passive motion (warm-up, cool-down): a fixed speed along the path, whatever the force.

    Inputs: pedal point (mm); speed (mm/s, ≥ 0, capped at ``params.v_max_mm_s``); for a circle
    the direction; for a line ``cpm_heading`` (+1 forward along +d, −1 back), which the caller
    keeps with :class:`CPMShuttle` so that the motion reverses at the segment ends, where this
    function stops it; ``located`` as for :func:`desired_velocity`. The normal pull and the
    feed-forward are those of the active planner. Raises :class:`PlannerError` on a negative or
    non-finite speed or a heading other than ±1.
    """
    v_t, located = _passive_v_t(
        point, trajectory, speed_mm_s, direction, params, cpm_heading=cpm_heading, located=located
    )
    return _compose(point, trajectory, located, v_t, params)


def plan_passive_velocity(
    point: Vec3,
    trajectory: Trajectory,
    speed_mm_s: float,
    direction: Direction,
    params: FPVCParams,
    *,
    cpm_heading: int = 1,
    located: PathPoint | None = None,
) -> PlannedVelocity:
    """``passive_velocity`` in a ``PlannedVelocity`` tuple, for the control loop."""
    v_t, located = _passive_v_t(
        point, trajectory, speed_mm_s, direction, params, cpm_heading=cpm_heading, located=located
    )
    return _planned(point, trajectory, located, v_t, params)


def next_cpm_heading(along_mm: float, length_mm: float, heading: int, tolerance_mm: float) -> int:
    """The CPM heading after this tick: reverses within ``tolerance_mm`` of the end it heads to.

    Inputs: position along d from P₀ (mm), segment length (mm), current heading (±1), tolerance
    (mm, ≥ 0). Output: the heading to use (±1).
    """
    if heading > 0 and along_mm >= length_mm - tolerance_mm:
        return -1
    if heading < 0 and along_mm <= tolerance_mm:
        return 1
    return heading


@dataclass(slots=True)
class CPMShuttle:
    """Back-and-forth heading for passive CPM motion on a segment of ``length_mm`` (mm).

    ``update(along_mm)`` returns the heading for :func:`passive_velocity`, turning back once the
    pedal is within ``tolerance_mm`` of the end it is heading to. The tolerance must exceed what
    the end approach leaves: with ``end_approach_s`` > 0 the pedal nears an end exponentially,
    so it never quite reaches it; 1 mm is reached ≈ ``end_approach_s``·ln(v·end_approach_s / 1 mm)
    after braking starts.
    """

    length_mm: float
    heading: int = 1
    tolerance_mm: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.length_mm) and self.length_mm > 0.0):
            raise PlannerError(f"length_mm must be a finite number > 0, got {self.length_mm!r}")
        if not (math.isfinite(self.tolerance_mm) and 0.0 <= self.tolerance_mm < self.length_mm / 2):
            raise PlannerError(
                f"tolerance_mm must be ≥ 0 and below half the segment, got {self.tolerance_mm!r}"
            )
        if self.heading not in (1, -1):
            raise PlannerError(f"heading must be +1 or -1, got {self.heading!r}")

    def update(self, along_mm: float) -> int:
        """Heading (±1 along +d) to use at ``along_mm`` (mm from P₀), reversing at the ends."""
        if not math.isfinite(along_mm):
            raise PlannerError(f"along_mm must be finite (mm), got {along_mm!r}")
        self.heading = next_cpm_heading(along_mm, self.length_mm, self.heading, self.tolerance_mm)
        return self.heading
