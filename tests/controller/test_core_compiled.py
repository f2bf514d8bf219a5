"""The compiled pure core gives bit-identical results to its Python sources (controller.core).

The Python sources are loaded a second time, as a world of their own (every ``controller.*``
module imported afresh with ``PureSourceFinder`` ahead of the compiled build), and the same
randomised inputs go through both worlds: kinematics, the path, the FPVC planner, the command
limiter, the leg model, the supervisor over a sequence of ticks (with and without a leg's
range-of-motion check) and the Kalman filter. Floats are compared by
their bits (``float.hex``), exceptions by type and message. Without a compiled build the
comparison tests skip (``scripts/build_core.py`` makes one); the fallback tests run always.
"""

from __future__ import annotations

import dataclasses
import enum
import importlib
import math
import os
import subprocess
import sys
from types import ModuleType, SimpleNamespace
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller import core

WORLD_MODULES = (
    "kinematics", "trajectory", "fpvc", "limiter", "leg", "safety", "kalman", "device",
    "session", "plan_command", "robot.reading", "session_run",
)  # fmt: skip


def _short(name: str) -> str:
    return name.rpartition(".")[2]  # "robot.reading" is the world's ``reading``


def _load_pure_world() -> SimpleNamespace:
    saved = {name: mod for name, mod in sys.modules.items() if name.startswith("controller.")}
    for name in saved:
        del sys.modules[name]
    finder = core.PureSourceFinder()
    sys.meta_path.insert(0, finder)
    try:
        modules = {
            _short(name): importlib.import_module(f"controller.{name}") for name in WORLD_MODULES
        }
    finally:
        sys.meta_path.remove(finder)
        for name in [name for name in sys.modules if name.startswith("controller.")]:
            del sys.modules[name]
        sys.modules.update(saved)
        # Importing a submodule also set it as an attribute of its package: put ours back.
        for name, module in saved.items():
            package, _, child = name.rpartition(".")
            if package in sys.modules:
                setattr(sys.modules[package], child, module)
    return SimpleNamespace(**modules)


def _compiled_world() -> SimpleNamespace:
    return SimpleNamespace(
        **{_short(name): importlib.import_module(f"controller.{name}") for name in WORLD_MODULES}
    )


COMPILED = all(core.compiled_modules().values())
needs_build = pytest.mark.skipif(
    not COMPILED, reason="no compiled core here (scripts/build_core.py builds it)"
)
PURE = _load_pure_world() if COMPILED else None
NATIVE = _compiled_world()


def plain(value: Any) -> Any:
    """A comparable, type-blind form: floats by their bits, containers and records by value."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, enum.Enum):
        return ("enum", type(value).__name__, plain(value.value))
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        return float.hex(value)
    if isinstance(value, tuple | list):
        return tuple(plain(item) for item in value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = dataclasses.fields(value)
        return (type(value).__name__, *(plain(getattr(value, f.name)) for f in fields))
    raise TypeError(f"no plain form for {type(value).__name__}")


def run(fn: Any) -> Any:
    try:
        return plain(fn())
    except (ValueError, ArithmeticError) as exc:
        return ("raised", type(exc).__name__, str(exc))


def both(fn: Any) -> None:
    """Run ``fn(world)`` in the pure and the compiled world; the results must be identical."""
    assert PURE is not None
    assert run(lambda: fn(PURE)) == run(lambda: fn(NATIVE))


finite = st.floats(allow_nan=False, allow_infinity=False)
offset = st.floats(-40.0, 40.0)
force = st.floats(-250.0, 250.0) | st.sampled_from([0.0, 10.0, -10.0, 1e-300, math.nan])
speed = st.floats(-400.0, 400.0)
vec = st.tuples(speed, speed, speed)
angle = st.floats(0.0, 2.0 * math.pi)
direction = st.sampled_from(["ccw", "cw"])
path_kind = st.sampled_from(["circle", "line"])


def pedal_point(world: SimpleNamespace, theta: float, dr: float, dx: float) -> tuple[float, ...]:
    circle = world.trajectory.DEFAULT_CIRCLE
    cx, cy, cz = circle.center
    r = circle.radius_mm + dr
    return (cx + dx, cy + r * math.cos(theta), cz + r * math.sin(theta))


def path(world: SimpleNamespace, kind: str) -> Any:
    return world.trajectory.DEFAULT_CIRCLE if kind == "circle" else world.trajectory.DEFAULT_LINE


def params(world: SimpleNamespace, feedforward: bool, end_approach_s: float) -> Any:
    return world.fpvc.FPVCParams(feedforward=feedforward, end_approach_s=end_approach_s)


SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@needs_build
@SETTINGS
@given(theta=angle, dr=offset, dx=offset, v=vec)
def test_kinematics_identical(theta: float, dr: float, dx: float, v: tuple[float, ...]) -> None:
    def fk(w: SimpleNamespace) -> Any:
        geometry = w.device.load_default_device().geometry
        lengths = w.kinematics.inverse(pedal_point(w, theta, dr, dx), geometry)
        pedal, angles = w.kinematics.forward_angles(lengths, geometry)
        return (
            lengths,
            pedal,
            w.kinematics.forward(lengths, geometry),
            w.kinematics.actuator_velocities(pedal, v, geometry, angles),
            w.kinematics.actuator_velocities(pedal, v, geometry),
        )

    both(fk)


@needs_build
@SETTINGS
@given(theta=angle, dr=offset, dx=offset, kind=path_kind)
def test_path_locate_identical(theta: float, dr: float, dx: float, kind: str) -> None:
    both(lambda w: path(w, kind).locate(pedal_point(w, theta, dr, dx)))


@needs_build
@SETTINGS
@given(
    theta=angle, dr=offset, dx=offset, mcf=force, kind=path_kind, way=direction,
    feedforward=st.booleans(), end_s=st.sampled_from([0.0, 0.1, 0.5]),
    passive_speed=st.floats(1.0, 200.0),
)  # fmt: skip
def test_planner_identical(  # noqa: PLR0917 - hypothesis passes what it draws by name
    theta: float, dr: float, dx: float, mcf: float, kind: str, way: str, feedforward: bool,
    end_s: float, passive_speed: float,
) -> None:  # fmt: skip
    def plan(w: SimpleNamespace) -> Any:
        trajectory = path(w, kind)
        p = pedal_point(w, theta, dr, dx)
        where = trajectory.locate(p)
        chosen = params(w, feedforward, end_s)
        return (
            w.fpvc.plan_velocity(p, mcf, trajectory, chosen, way, located=where),
            w.fpvc.plan_velocity(p, mcf, trajectory, chosen, way),
            w.fpvc.plan_passive_velocity(
                p, trajectory, passive_speed, way, chosen, cpm_heading=-1, located=where
            ),
            w.fpvc.tangential_speed(abs(mcf) if math.isfinite(mcf) else 0.0, chosen),
        )

    both(plan)


plan_stage_inputs = {
    "theta": angle, "dr": offset, "dx": offset, "mcf": force, "kind": path_kind,
    "way": direction, "feedforward": st.booleans(), "cap": st.sampled_from([30.0, 150.0, 400.0]),
    "resume": st.sampled_from([None, 0.5, 0.25]), "with_angles": st.booleans(), "v": vec,
}  # fmt: skip


def plan_stage(w: SimpleNamespace, draw: dict[str, Any]) -> Any:
    geometry = w.device.load_default_device().geometry
    trajectory = path(w, draw["kind"])
    lengths = w.kinematics.inverse(pedal_point(w, draw["theta"], draw["dr"], draw["dx"]), geometry)
    pedal, angles = w.kinematics.forward_angles(lengths, geometry)
    angles = angles if draw["with_angles"] else None
    where = trajectory.locate(pedal)
    chosen = params(w, draw["feedforward"], 0.1)
    pc = w.plan_command
    cap, resume, way = draw["cap"], draw["resume"], draw["way"]
    vx, vy, vz = draw["v"]
    return (
        pc.active_command(pedal, angles, draw["mcf"], trajectory, chosen, way, where, geometry,
                          cap, resume),
        pc.passive_command(pedal, angles, trajectory, 60.0, way, chosen, -1, where, geometry,
                           cap, resume),
        pc.approach_command(pedal, angles, vx, vy, vz, geometry, cap),
    )  # fmt: skip


@needs_build
@SETTINGS
@given(draw=st.fixed_dictionaries(plan_stage_inputs))
def test_plan_stage_identical(draw: dict[str, Any]) -> None:
    both(lambda w: plan_stage(w, draw))


@SETTINGS
@given(draw=st.fixed_dictionaries(plan_stage_inputs))
def test_plan_stage_is_the_planner_then_the_cap_then_the_jacobian(draw: dict[str, Any]) -> None:
    # The loop's former steps written out, call by call: the one call gives the same bits.
    w = NATIVE
    geometry = w.device.load_default_device().geometry
    trajectory = path(w, draw["kind"])
    lengths = w.kinematics.inverse(pedal_point(w, draw["theta"], draw["dr"], draw["dx"]), geometry)
    pedal, angles = w.kinematics.forward_angles(lengths, geometry)
    angles = angles if draw["with_angles"] else None
    where = trajectory.locate(pedal)
    chosen = params(w, draw["feedforward"], 0.1)
    cap, resume = draw["cap"], draw["resume"]

    def by_steps() -> Any:
        (vx, vy, vz), (tx, ty, tz), v_n, v_t, at = w.fpvc.plan_velocity(
            pedal, draw["mcf"], trajectory, chosen, draw["way"], located=where
        )
        if resume is not None:
            cut = 1.0 - resume
            vx, vy, vz = vx - cut * tx, vy - cut * ty, vz - cut * tz
            v_t *= resume
        speed_sq = vx * vx + vy * vy + vz * vz
        if speed_sq > cap * cap:
            scale = cap / math.sqrt(speed_sq)
            vx, vy, vz = vx * scale, vy * scale, vz * scale
        if at is pedal or at == pedal:
            planned = w.kinematics.actuator_velocities(pedal, (vx, vy, vz), geometry, angles)
        else:
            planned = w.kinematics.actuator_velocities(at, (vx, vy, vz), geometry)
        return planned, v_n, v_t

    assert run(by_steps) == run(
        lambda: w.plan_command.active_command(
            pedal, angles, draw["mcf"], trajectory, chosen, draw["way"], where, geometry, cap,
            resume,
        )
    )  # fmt: skip


@needs_build
@SETTINGS
@given(
    planned=vec, previous=vec,
    lengths=st.tuples(*[st.floats(-50.0, 700.0)] * 3), period_s=st.sampled_from([0.002, 0.01]),
)  # fmt: skip
def test_limiter_identical(
    planned: tuple[float, ...], previous: tuple[float, ...], lengths: tuple[float, ...],
    period_s: float,
) -> None:  # fmt: skip
    def limit(w: SimpleNamespace) -> Any:
        bounds = w.limiter.CommandLimits.for_device(w.device.load_default_device(), period_s)
        return (bounds, w.limiter.limit_command(planned, previous, lengths, bounds))

    both(limit)


tick_inputs = st.fixed_dictionaries(
    {
        "theta": angle, "dr": offset, "dx": st.floats(-5.0, 5.0), "mcf": force,
        "filtered": st.floats(-250.0, 250.0), "age_s": st.sampled_from([0.0, 0.001, 0.01, 1.0]),
        "flags": st.sampled_from([1, 1, 1, 0, 3, 5, 9, 17]), "error_mm": st.floats(-60.0, 60.0),
        "missed": st.integers(0, 12), "link_ok": st.booleans(), "estop": st.booleans(),
        "velocity": vec, "commanded": vec,
        "kinematics_error": st.sampled_from([None, None, None, "unreachable"]),
    }
)  # fmt: skip


@needs_build
@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    ticks=st.lists(tick_inputs, min_size=1, max_size=80), session=st.booleans(),
    knee_limit=st.none() | st.floats(60.0, 135.0),
)  # fmt: skip
def test_supervisor_sequence_identical(
    ticks: list[dict[str, Any]], session: bool, knee_limit: float | None
) -> None:
    def supervise(w: SimpleNamespace) -> Any:
        device = w.device.load_default_device()
        supervisor = w.safety.SafetySupervisor(
            device.limits, device.geometry, w.session.SafetyConfig(), 0.002
        )
        if knee_limit is not None:
            supervisor.set_leg(w.session.LegSpec(
                thigh_mm=430.0, calf_mm=400.0, hip_mm=(-1050.0, 936.0),
                ankle_offset_mm=(0.0, 67.0), rom=w.session.RomSpec(knee_flexion_deg=knee_limit),
            ))  # fmt: skip
        s = w.safety.SafetyInputs(session_active=session, running=session)
        verdicts = []
        for k, t in enumerate(ticks):
            now = k * 0.002
            p = pedal_point(w, t["theta"], t["dr"], t["dx"])
            s.tick, s.time_s, s.now_s = k, now, now
            s.lengths_mm = w.kinematics.inverse(p, device.geometry)
            s.velocities_mm_s, s.commanded_mm_s = t["velocity"], t["commanded"]
            s.mcf_n, s.mcf_filtered_n = t["mcf"], t["filtered"]
            s.timestamp_s = s.force_timestamp_s = now - t["age_s"]
            s.flags, s.pedal_mm, s.error_mm = t["flags"], p, t["error_mm"]
            s.kinematics_error, s.missed_deadlines = t["kinematics_error"], t["missed"]
            s.link_ok, s.estop_requested = t["link_ok"], t["estop"]
            verdicts.append(supervisor.check(s))
            verdicts.append(supervisor.check_command(t["commanded"], k, now))
            verdicts.append((supervisor.hip_deg, supervisor.knee_deg))
        return (verdicts, supervisor.spasm_count)

    both(supervise)


@needs_build
@SETTINGS
@given(
    theta=angle, dr=offset, dx=offset, thigh=st.floats(300.0, 500.0),
    calf=st.floats(300.0, 500.0), hip=st.floats(-60.0, 150.0), knee=st.floats(0.0, 170.0),
)  # fmt: skip
def test_leg_identical(  # noqa: PLR0917 - hypothesis passes what it draws by name
    theta: float, dr: float, dx: float, thigh: float, calf: float, hip: float, knee: float
) -> None:
    def angles(w: SimpleNamespace) -> Any:
        leg = w.leg.LegModel(thigh, calf, -1050.0, 935.0, 0.0, 67.0)
        _, y, z = pedal_point(w, theta, dr, dx)
        estimated = w.leg.estimate_angles(y, z, leg)
        return (
            estimated,
            w.leg.pedal_of(hip, knee, leg),
            w.leg.rom_violation(*estimated, w.leg.RomLimits(knee_flexion_deg=100.0), 5.0),
            run(lambda: w.leg.solve(y, z, leg)),
        )

    both(angles)


@needs_build
@SETTINGS
@given(zs=st.lists(st.floats(-300.0, 300.0), min_size=1, max_size=200))
def test_kalman_identical(zs: list[float]) -> None:
    def filtered(w: SimpleNamespace) -> Any:
        kalman = w.kalman.ScalarKalman()
        return [kalman.update(z) for z in zs]

    both(filtered)


@needs_build
def test_the_worlds_really_differ() -> None:
    # The comparison means something only if one side is the build and the other the sources.
    assert PURE is not None
    for short in ("kinematics", "fpvc", "safety", "limiter", "leg", "reading", "session_run"):
        native: ModuleType = getattr(NATIVE, short)
        pure: ModuleType = getattr(PURE, short)
        assert str(native.__file__).endswith(".so"), native.__file__
        assert str(pure.__file__).endswith(".py"), pure.__file__


@pytest.mark.parametrize("world", ["pure", "compiled"])
def test_robot_state_keeps_the_frozen_dataclass_contract(world: str) -> None:
    # RobotState is a plain class (a native constructor once compiled) that behaves as the
    # frozen dataclass it replaced: fields in order, read-only, equal and hashed by value.
    if world == "pure" and PURE is None:
        pytest.skip("no compiled core here: the sources are the only world")
    w = PURE if world == "pure" else NATIVE
    assert w is not None
    reading_module = w.reading
    flags = reading_module.RobotFlags.ENABLED | reading_module.RobotFlags.SIMULATED
    state = reading_module.RobotState((400.0, 410.0, 420.0), (1.0, -2.0, 0.5), 5.0, 1.5, 1.4, flags)
    same = reading_module.RobotState(
        lengths_mm=(400.0, 410.0, 420.0), velocities_mm_s=(1.0, -2.0, 0.5), mcf_n=5.0,
        timestamp_s=1.5, force_timestamp_s=1.4, flags=flags,
    )  # fmt: skip
    assert state.lengths_mm == (400.0, 410.0, 420.0)
    assert state.velocities_mm_s == (1.0, -2.0, 0.5)
    assert (state.mcf_n, state.timestamp_s, state.force_timestamp_s) == (5.0, 1.5, 1.4)
    assert state.flags is flags
    assert state == same
    assert hash(state) == hash(same)
    other = reading_module.RobotState(state.lengths_mm, state.velocities_mm_s, 5.5, 1.5, 1.4, flags)
    assert state != other
    assert repr(state) == (
        "RobotState(lengths_mm=(400.0, 410.0, 420.0), velocities_mm_s=(1.0, -2.0, 0.5), "
        f"mcf_n=5.0, timestamp_s=1.5, force_timestamp_s=1.4, flags={flags!r})"
    )
    for name in ("lengths_mm", "velocities_mm_s", "mcf_n", "timestamp_s", "flags"):
        with pytest.raises(AttributeError):
            setattr(state, name, getattr(state, name))


def _describe(env: dict[str, str]) -> str:
    code = "from controller import core; print(core.describe())"
    result = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    return result.stdout.strip()


def test_pure_env_forces_the_sources() -> None:
    env = {**os.environ, core.PURE_ENV: "1"}
    assert _describe(env) == f"pure-Python core ({core.PURE_ENV}=1)"


def test_a_stale_build_is_not_used(monkeypatch: pytest.MonkeyPatch, tmp_path: Any) -> None:
    # A stamp that does not match the sources (a source edited after the build) makes the
    # package fall back to the sources, whether or not a build is present.
    monkeypatch.setattr(core, "STAMP_PATH", tmp_path / "stamp.json")
    (tmp_path / "stamp.json").write_text('{"controller.kinematics": "0"}')
    monkeypatch.setattr(core, "extension_paths", lambda: [tmp_path / "kinematics.so"])
    assert core.build_state() == "stale"
    core.write_stamp()
    assert core.build_state() == "current"
    monkeypatch.setattr(core, "extension_paths", list)
    assert core.build_state() == "none"


_SESSION_SCRIPT = """
import asyncio, hashlib, sys
from controller import core
from controller.clock import SimClock
from controller.device import load_default_device
from controller.loop import ControlLoop, run_session
from controller.robot.patient import VirtualPatient
from controller.robot.sim import ActuatorStall, SimRobot
from controller.session import SessionSpec
from controller.states import State

seed, stall = int(sys.argv[1]), sys.argv[2] == "stall"


async def main():
    device = load_default_device()
    clock = SimClock()
    patient = VirtualPatient(seed=seed)
    robot = SimRobot(device, clock.now, patient=patient, seed=seed)
    robot.place((0.0, -670.0, 620.0))
    loop = ControlLoop(robot, device, clock)
    await loop.run(until=lambda: loop.state is State.READY, max_ticks=1000)
    spec = SessionSpec(session_id="same", mode="motomed", duration_s=12.0)
    patient.start_task(spec.trajectory.build(), "motomed", "ccw")
    if stall:
        robot.inject(ActuatorStall(actuator=2), at_s=clock.now() + 6.0, duration_s=0.5)
    digest = hashlib.sha256()
    chunks = []

    async def journal():
        while True:
            chunks.append(await loop.telemetry.record.get())

    consumer = asyncio.create_task(journal())
    summary = await run_session(loop, spec, max_s=40.0)
    await asyncio.sleep(0)
    consumer.cancel()
    for chunk in chunks:
        for name, data in chunk.columns.items():
            digest.update(name.encode() + data)
    print(core.describe())
    print(sum(chunk.n_samples for chunk in chunks), digest.hexdigest())
    print(repr(summary))


asyncio.run(main())
"""


@needs_build
@pytest.mark.parametrize(("seed", "fault"), [(1, "none"), (7, "stall")])
def test_simulated_session_identical(seed: int, fault: str) -> None:
    # The simulated robot's physics, the session features and the telemetry packing are
    # compiled too: a whole session through the real loop, on each side, gives the same bytes.
    outputs = []
    for pure in (True, False):
        env = {k: v for k, v in os.environ.items() if k != core.PURE_ENV}
        if pure:
            env[core.PURE_ENV] = "1"
        result = subprocess.run(
            [sys.executable, "-c", _SESSION_SCRIPT, str(seed), fault],
            env=env, capture_output=True, text=True, check=True, timeout=300,
        )  # fmt: skip
        described, samples, rest = result.stdout.split("\n", 2)
        assert described.startswith("pure" if pure else "compiled"), described
        assert int(samples.split()[0]) > 5000
        outputs.append(samples + "\n" + rest)
    assert outputs[0] == outputs[1]


def test_records_crossing_processes_pickle_compiled_or_not() -> None:
    # Worker processes (helrr simulate cohort --workers) return summaries and telemetry.
    import pickle

    from controller.features import MCFFeatures
    from controller.robot.reading import RobotFlags, RobotState
    from controller.states import State, Transition, Trigger
    from controller.telemetry import COLUMN_NAMES, TelemetryChunk

    records = [
        MCFFeatures(1.5, 2.5, 3.5, 4.5, 6, 70),
        Transition(State.IDLE, State.READY, next(iter(Trigger)), 12, "why"),
        TelemetryChunk.from_arrays("pickled", 3, 40, {name: [1, 0] for name in COLUMN_NAMES}),
        RobotState((400.0, 410.0, 420.0), (1.0, -2.0, 0.5), 5.0, 1.5, 1.4, RobotFlags.ENABLED),
    ]
    for record in records:
        assert pickle.loads(pickle.dumps(record)) == record
