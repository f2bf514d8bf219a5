"""Synthetic cohorts: virtual patients through the paper's parameter sweeps, stored as sessions.

``helrr simulate cohort --subjects N --tasks M --seed S`` draws N virtual patients
(``controller.robot.patient.sample_profile``: different strengths, reaction times, tremor,
fatigue and — hidden — preferred effort and tolerance), runs each through M tasks on the real
controller (``ControlLoop`` with its safety supervisor and Kalman filter driving a ``SimRobot``
on a ``SimClock``), and stores every task as a real training session flagged ``synthetic``: its
telemetry chunks (checked and sealed as the robot link stores them), its summary (the loop's
features of the filtered MCF over the active phase) and the virtual patient's questionnaire
answer. The patient's hidden reasoning is never stored: a participation model trained on the
database sees what it would see of a person — the force and the answer.

**Tasks** (the paper's §3.3, Figs. 9–10): in each mode (MOTomed, CPM) one FPVC parameter at a
time is swept over five levels with the other two at their defaults — k_l 5, 6.25, 7.5, 8.75,
10 mm/(N·s); F_i 2, 6, 10, 14, 18 N; V_lm 30, 50, 70, 90, 110 mm/s — 2 × 3 × 5 = 30 tasks, the
paper's 30 per subject. The paper names the extremes it shows (k_l 0.5, F_i 18, V_lm 3 and 11,
in its printed units that DESIGN.md §5 reads as cm); the steps between are ours. More tasks
repeat the sweep; each sweep runs in a shuffled order per subject, so a parameter is not
confounded with the order (strength recovers between tasks, as in the paper's rests).

**Shortened tasks.** The paper's tasks last 10 minutes; ours last ``task_s`` (default 60 s,
about 8 MOTomed or 10 CPM cycles) and run at T = 10 ms (100 Hz, a period the controller
supports), which together make a task ≈ 0.7 s of CPU here instead of ≈ 50 s. The features are
per-sample averages (MAV, RMS, VAR) and so do not depend on the length; ZC counts crossings
and scales with it (≈ 2 per cycle).
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
import math
import random
import secrets
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any, Final

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.audit import SYSTEM_ACTOR, record_audit
from backend.models import (
    Questionnaire,
    SafetyEvent,
    SessionStatus,
    Subject,
    TelemetryChunk,
    TrainingSession,
    User,
)
from backend.schemas.sessions import program_json, trajectory_json
from backend.telemetry_store import (
    CODEC_V1,
    SENT_KEY,
    Expected,
    RawChunk,
    chunk_checksum,
    encode_raw,
    seal_session,
    validate_chunk,
)
from controller.clock import SimClock
from controller.device import DeviceConfig, load_default_device
from controller.fpvc import DEFAULT_PARAMS, Direction, FPVCParams
from controller.loop import ControlLoop, SessionSummary, run_session
from controller.robot.factory import sim_config_from_options
from controller.robot.patient import (
    PatientProfile,
    QuestionnaireAnswer,
    VirtualPatient,
    sample_profile,
)
from controller.robot.sim import SimRobot
from controller.safety import SafetyEvent as LoopSafetyEvent
from controller.session import Mode, SessionSpec, TrajectorySpec
from controller.states import State, TransitionError
from controller.telemetry import TelemetryChunk as LoopChunk
from controller.trajectory import Trajectory

__all__ = [
    "ANSWER_CUTS",
    "COHORT_USERNAME",
    "DEFAULT_PERIOD_S",
    "DEFAULT_TASK_S",
    "SWEEP_LEVELS",
    "CohortConfig",
    "CohortError",
    "CohortReport",
    "CohortTask",
    "SimulatedTask",
    "ensure_cohort_user",
    "noise_free_score",
    "plan_tasks",
    "run_cohort",
    "simulate_subject",
    "simulate_task",
    "simulate_task_async",
    "store_task",
    "sweep_tasks",
]

logger = logging.getLogger(__name__)

SWEEP_LEVELS: Final[dict[str, tuple[float, ...]]] = {
    "k_l_mm_per_n_s": (5.0, 6.25, 7.5, 8.75, 10.0),
    "f_i_n": (2.0, 6.0, 10.0, 14.0, 18.0),
    "v_lm_mm_s": (30.0, 50.0, 70.0, 90.0, 110.0),
}
"""The levels of each swept FPVC parameter (mm/(N·s), N, mm/s); the others stay at default."""

SWEEP_MODES: Final[tuple[Mode, ...]] = ("motomed", "cpm")

DEFAULT_TASK_S: Final = 60.0
"""Active time of a simulated task, s (the paper's are 10 min; see the module docstring)."""

DEFAULT_PERIOD_S: Final = 0.01
"""Control period of simulated tasks, s (100 Hz)."""

COHORT_USERNAME: Final = "synthetic-cohort"
"""The inactive account recorded as the therapist of simulated sessions."""

ANSWER_CUTS: Final = (-1.5, -0.5, 0.5, 1.5)
"""The virtual patient's cuts of its latent score into 1–5 (``controller.robot.patient``'s
hidden model); used only to say how predictable a simulated cohort is at best."""

_ARM_TICKS: Final = 100
_FINISH_MARGIN_S: Final = 60.0
_FINAL_STATE_TO_STATUS: Final[dict[str, SessionStatus]] = {
    # The same mapping as the robot link's summary (backend.link.endpoint).
    "stopped": "completed",
    "fault": "fault",
    "estop": "aborted",
}


def noise_free_score(answer: QuestionnaireAnswer) -> int:
    """The score the virtual patient would have given without its answer noise (hidden).

    For the cohort report only: the share of answers equal to it is the accuracy a model that
    knew everything about a task but the noise could reach. Never stored, never a model input.
    """
    latent = answer.hidden.latent - answer.hidden.noise
    return 1 + sum(1 for cut in ANSWER_CUTS if latent > cut)


class CohortError(ValueError):
    """A cohort that cannot be simulated or stored as asked; the message names the option."""


@dataclass(frozen=True)
class CohortTask:
    """One task of a subject: the mode, which parameter the sweep varies, the parameters.

    Attributes:
        mode: "motomed" (circle) or "cpm" (line).
        varied: the swept parameter's field name (``k_l_mm_per_n_s``, ``f_i_n``, ``v_lm_mm_s``).
        params: the FPVC parameters of the task.
        direction: MOTomed turning direction (CPM ignores it).
    """

    mode: Mode
    varied: str
    params: FPVCParams
    direction: Direction = "ccw"


def sweep_tasks(
    base: FPVCParams = DEFAULT_PARAMS, modes: Sequence[Mode] = SWEEP_MODES
) -> tuple[CohortTask, ...]:
    """The paper's sweep: per mode, each parameter over its levels, the others at ``base``."""
    return tuple(
        CohortTask(mode, name, base.model_copy(update={name: level}))
        for mode in modes
        for name, levels in SWEEP_LEVELS.items()
        for level in levels
    )


def plan_tasks(
    n_tasks: int, rng: random.Random, base: FPVCParams = DEFAULT_PARAMS
) -> tuple[CohortTask, ...]:
    """``n_tasks`` tasks: whole sweeps, each in an order shuffled by ``rng``, cut at n_tasks."""
    if n_tasks < 1:
        raise CohortError(f"--tasks must be ≥ 1, got {n_tasks}")
    sweep = sweep_tasks(base)
    planned: list[CohortTask] = []
    while len(planned) < n_tasks:
        order = list(sweep)
        rng.shuffle(order)
        planned.extend(order)
    return tuple(planned[:n_tasks])


def _simulate_all(
    profile: PatientProfile,
    tasks: Sequence[CohortTask],
    seed: int,
    task_s: float,
    period_s: float,
) -> list[SimulatedTask]:
    """A worker process's job: one subject's tasks (the device is the default one)."""
    logging.getLogger("controller").setLevel(logging.WARNING)
    return list(simulate_subject(profile, tasks, seed=seed, task_s=task_s, period_s=period_s))


def _start_point(trajectory: Trajectory, mode: Mode) -> tuple[float, float, float]:
    # On the path, at rest: the top of the circle, the near end of the line segment.
    return trajectory.point_at(0.25 if mode == "motomed" else 0.0)


@dataclass(frozen=True)
class SimulatedTask:
    """A task as it ran.

    Attributes:
        task: what was asked.
        spec: the session spec the loop ran.
        summary: the loop's end-of-session summary (features of the filtered MCF).
        chunks: the session's telemetry, in seq order.
        safety_events: the safety events of the session.
        answer: the virtual patient's questionnaire answer (its ``hidden`` part is for tests
            of the simulation only and is never stored).
        cpu_s: process CPU time the simulation took, s.
    """

    task: CohortTask
    spec: SessionSpec
    summary: SessionSummary
    chunks: tuple[LoopChunk, ...]
    safety_events: tuple[LoopSafetyEvent, ...]
    answer: QuestionnaireAnswer
    cpu_s: float


async def simulate_task_async(
    patient: VirtualPatient,
    task: CohortTask,
    *,
    session_id: str = "cohort",
    task_s: float = DEFAULT_TASK_S,
    period_s: float = DEFAULT_PERIOD_S,
    device: DeviceConfig | None = None,
    robot_seed: int = 0,
) -> SimulatedTask:
    """Run one task of ``patient`` through the controller on virtual time and ask its answer.

    A fresh robot (pedal at rest on the path), clock and loop; the patient keeps its identity
    and random stream across tasks (``start_task`` resets its strength and experience).

    Raises:
        CohortError: the simulated robot did not arm, or the session could not be ended.
        SessionLimitError: parameters beyond the device's hard caps (a ValueError).
    """
    cpu0 = time.process_time()
    device = device if device is not None else load_default_device()
    spec = SessionSpec(
        session_id=session_id,
        mode=task.mode,
        trajectory=TrajectorySpec(kind="circle" if task.mode == "motomed" else "line"),
        direction=task.direction,
        params=task.params,
        duration_s=task_s,
        period_s=period_s,
    )
    spec.validate_for(device)
    trajectory = spec.trajectory.build()
    clock = SimClock()
    robot = SimRobot(
        device, clock.now, patient=patient, config=sim_config_from_options(device), seed=robot_seed
    )
    robot.place(_start_point(trajectory, task.mode))
    # Virtual time is never late: arm at the first healthy tick (the cohorts stay as they were).
    loop = ControlLoop(robot, device, clock, period_s=period_s, arm_after_ticks=1)
    await loop.run(until=lambda: loop.state is State.READY, max_ticks=_ARM_TICKS)
    if loop.state is not State.READY:
        raise CohortError(f"task {session_id}: the simulated robot did not become ready")
    patient.start_task(trajectory, task.mode, task.direction)
    try:
        summary = await run_session(loop, spec, max_s=task_s + _FINISH_MARGIN_S)
    except TimeoutError:
        # Held in spasm pauses by a patient who keeps straining: stop it, keep the record.
        try:
            loop.stop()
            summary = await run_session(loop, spec, max_s=_FINISH_MARGIN_S)
        except (TimeoutError, TransitionError) as exc:
            raise CohortError(f"task {session_id}: the session could not be ended: {exc}") from exc
    finally:
        patient.end_task()
    answer = patient.answer_questionnaire(summary)
    chunks = tuple(loop.telemetry.record.drain())
    events = tuple(e for e in loop.events.drain() if isinstance(e, LoopSafetyEvent))
    return SimulatedTask(
        task=task,
        spec=spec,
        summary=summary,
        chunks=chunks,
        safety_events=events,
        answer=answer,
        cpu_s=time.process_time() - cpu0,
    )


def simulate_task(patient: VirtualPatient, task: CohortTask, **options: Any) -> SimulatedTask:
    """Synchronous :func:`simulate_task_async` (not callable inside a running event loop)."""
    done: list[SimulatedTask] = []

    async def simulate() -> None:
        # The result leaves through ``done``, not as the main task's result: Python 3.11's
        # asyncio.run formats its finished main task (result included) when it puts SIGINT's
        # handler back, and the repr of every telemetry chunk cost ~0.2 s a task.
        done.append(await simulate_task_async(patient, task, **options))

    asyncio.run(simulate())
    return done[0]


def simulate_subject(
    profile: PatientProfile,
    tasks: Sequence[CohortTask],
    *,
    seed: int,
    task_s: float = DEFAULT_TASK_S,
    period_s: float = DEFAULT_PERIOD_S,
    device: DeviceConfig | None = None,
) -> Iterator[SimulatedTask]:
    """One virtual patient through ``tasks`` in order (lazily, one task per ``next``).

    ``seed`` seeds the patient and, per task, the robot's sensor noise: reproducible.
    """
    rng = random.Random(seed)
    patient = VirtualPatient(profile, seed=rng.getrandbits(32))
    device = device if device is not None else load_default_device()
    for i, task in enumerate(tasks):
        yield simulate_task(
            patient,
            task,
            session_id=f"cohort-{i}",
            task_s=task_s,
            period_s=period_s,
            device=device,
            robot_seed=rng.getrandbits(32),
        )


# -- storage ------------------------------------------------------------------------------------


def _summary_json(summary: SessionSummary) -> dict[str, Any]:
    """The summary in the robot link's shape (``SummaryReport`` fields) plus the loop's extras."""
    f = summary.features
    return {
        "final_state": summary.final_state.value,
        "reason": summary.reason,
        "duration_s": summary.duration_s,
        "cycles": summary.cycles,
        "distance_mm": summary.distance_mm,
        "mean_speed_mm_s": summary.mean_speed_mm_s,
        "rms_error_mm": summary.rms_error_mm,
        "mav_n": None if f is None else f.mav_n,
        "rms_n": None if f is None else f.rms_n,
        "var_n2": None if f is None else f.var_n2,
        "var_mean_removed_n2": None if f is None else f.var_mean_removed_n2,
        "zc": None if f is None else f.zc,
        "telemetry_chunks": summary.telemetry_chunks,
        "dropped_samples": summary.dropped_samples,
        "active_s": summary.active_s,
        "active_cycles": summary.active_cycles,
        "active_distance_mm": summary.active_distance_mm,
        "spasms": summary.spasms,
        "safety_events": summary.safety_events,
        "overruns": summary.overruns,
        SENT_KEY: {
            "first_tick": summary.first_tick,
            "last_tick": summary.last_tick,
            "n_samples": summary.samples,
        },
    }


def store_task(
    db: Session,
    *,
    subject: Subject,
    therapist: User,
    sim: SimulatedTask,
    started_at: dt.datetime,
    comment: str = "answered by the virtual patient (synthetic cohort)",
) -> TrainingSession:
    """Store a simulated task as a synthetic session (flushed, not committed).

    The row holds the spec as ``POST /sessions`` stores it, the summary as the robot link
    stores it, every telemetry chunk (validated and checksummed as on ingest, then sealed),
    the safety events and the questionnaire answer (feeling and score only).
    """
    spec, summary = sim.spec, sim.summary
    params = spec.params.model_dump(mode="json")
    row = TrainingSession(
        subject_id=subject.id,
        therapist_id=therapist.id,
        mode=spec.mode,
        trajectory=trajectory_json(spec.trajectory),
        direction=spec.direction if spec.mode == "motomed" else None,
        program=program_json(spec.program, spec.safety, spec.period_s, segments=spec.segments),
        params_at_start=params,
        params_current=dict(params),
        duration_target_s=spec.total_duration_s(),
        cycle_target=spec.cycle_target,
        status=_FINAL_STATE_TO_STATUS.get(summary.final_state.value, "aborted"),
        synthetic=True,
        started_at=started_at,
        ended_at=started_at + dt.timedelta(seconds=summary.duration_s),
    )
    db.add(row)
    db.flush()
    first_tick: int | None = None
    last_tick: int | None = None
    n_samples = 0
    for chunk in sim.chunks:
        raw = validate_chunk(
            RawChunk(seq=chunk.seq, first_tick=chunk.first_tick, n_samples=chunk.n_samples,
                     columns=chunk.columns)
        )  # fmt: skip
        db.add(
            TelemetryChunk(
                session_id=row.id,
                seq=chunk.seq,
                first_tick=chunk.first_tick,
                n_samples=chunk.n_samples,
                codec=CODEC_V1,
                data=encode_raw(raw),
                checksum=chunk_checksum(raw),
            )
        )
        first_tick = chunk.first_tick if first_tick is None else min(first_tick, chunk.first_tick)
        last_tick = chunk.last_tick if last_tick is None else max(last_tick, chunk.last_tick)
        n_samples += chunk.n_samples
    row.first_tick, row.last_tick, row.n_samples = first_tick, last_tick, n_samples
    row.summary = _summary_json(summary)
    for event in sim.safety_events:
        db.add(
            SafetyEvent(
                session_id=row.id,
                tick=event.tick,
                time_s=event.time_s,
                kind=event.kind,
                value=event.value if math.isfinite(event.value) else None,
                threshold=event.threshold if math.isfinite(event.threshold) else None,
                message=event.message,
            )
        )
    db.add(
        Questionnaire(
            session_id=row.id, feeling=sim.answer.feeling, score=sim.answer.score, comment=comment
        )
    )
    db.flush()
    seal_session(
        db=db,
        session=row,
        expected=Expected(
            first_tick=summary.first_tick, last_tick=summary.last_tick, n_samples=summary.samples
        ),
    )
    return row


def ensure_cohort_user(db: Session, password_hash: Callable[[str], str]) -> User:
    """The inactive ``synthetic-cohort`` account, made on first use (committed).

    ``password_hash`` hashes a random password nobody knows; the account cannot sign in.
    """
    user = db.scalar(sa.select(User).where(User.username == COHORT_USERNAME))
    if user is not None:
        return user
    user = User(
        username=COHORT_USERNAME,
        display_name="Synthetic cohort (virtual patients)",
        password_hash=password_hash(secrets.token_urlsafe(32)),
        role="therapist",
        active=False,
    )
    db.add(user)
    db.commit()
    return user


@dataclass(frozen=True)
class CohortConfig:
    """A cohort to simulate.

    Attributes:
        subjects: virtual patients (1–100).
        tasks: tasks per patient (1–300).
        seed: seeds the patients' profiles, task orders, noise and answers.
        task_s: active time of each task, s (10–600).
        period_s: control period, s (0.002, 0.005 or 0.01).
        code_prefix: subject codes are ``<prefix>-<seed>-<n>``.
    """

    subjects: int = 3
    tasks: int = 30
    seed: int = 0
    task_s: float = DEFAULT_TASK_S
    period_s: float = DEFAULT_PERIOD_S
    code_prefix: str = "SIM"

    def __post_init__(self) -> None:
        if not 1 <= self.subjects <= 100:
            raise CohortError(f"--subjects must be in 1..100, got {self.subjects}")
        if not 1 <= self.tasks <= 300:
            raise CohortError(f"--tasks must be in 1..300, got {self.tasks}")
        if not (math.isfinite(self.task_s) and 10.0 <= self.task_s <= 600.0):
            raise CohortError(f"--task-seconds must be in 10..600 s, got {self.task_s}")
        if not any(math.isclose(self.period_s, p) for p in (0.002, 0.005, 0.01)):
            raise CohortError(f"--period must be 0.002, 0.005 or 0.01 s, got {self.period_s}")
        if not (self.code_prefix.isascii() and self.code_prefix.replace("-", "").isalnum()):
            raise CohortError(f"--prefix must be letters, digits and '-', got {self.code_prefix!r}")

    def subject_code(self, index: int) -> str:
        """The code of subject ``index`` (0-based)."""
        return f"{self.code_prefix}-{self.seed}-{index + 1:02d}"


@dataclass(frozen=True)
class CohortReport:
    """What a cohort run stored and how fast.

    Attributes:
        subject_ids, subject_codes: the subjects made.
        session_ids: the sessions stored, subject by subject, in task order.
        statuses: session status → count.
        simulated_s: active task time simulated, s.
        noise_free_agreement: share of answers equal to the noise-free score
            (:func:`noise_free_score`): about the best exact-score accuracy any model can reach.
        wall_s: time the run took (simulation and storage), s.
        cpu_s: CPU time of this process, s (with workers, their simulation is not in it).
    """

    subject_ids: tuple[int, ...]
    subject_codes: tuple[str, ...]
    session_ids: tuple[int, ...]
    statuses: dict[str, int]
    simulated_s: float
    noise_free_agreement: float
    wall_s: float
    cpu_s: float

    @property
    def sessions_per_s(self) -> float:
        """Sessions stored per wall-clock second."""
        return len(self.session_ids) / self.wall_s if self.wall_s > 0.0 else math.inf

    def as_dict(self) -> dict[str, Any]:
        return {
            "subjects": [
                {"id": i, "code": c}
                for i, c in zip(self.subject_ids, self.subject_codes, strict=True)
            ],
            "sessions": len(self.session_ids),
            "session_ids": list(self.session_ids),
            "statuses": dict(self.statuses),
            "simulated_s": self.simulated_s,
            "noise_free_agreement": self.noise_free_agreement,
            "wall_s": self.wall_s,
            "cpu_s": self.cpu_s,
            "sessions_per_s": self.sessions_per_s,
        }


def run_cohort(
    db: Session,
    config: CohortConfig,
    *,
    therapist: User,
    device: DeviceConfig | None = None,
    now: Callable[[], dt.datetime] = lambda: dt.datetime.now(dt.UTC),
    progress: Callable[[str, int, int], None] | None = None,
    workers: int = 1,
) -> CohortReport:
    """Simulate and store a cohort; each subject's sessions are committed together.

    Args:
        db: the database session.
        config: subjects, tasks, seed, task length, period.
        therapist: recorded as the sessions' therapist (e.g. :func:`ensure_cohort_user`).
        device: the simulated robot (default: the default device).
        now: wall clock for the sessions' start times.
        progress: called with (subject code, task done, tasks) after each task.
        workers: processes simulating subjects in parallel (1: this process); storage stays
            in this process, subject by subject, and the cohort is the same for any number.

    Raises:
        CohortError: a subject code already exists (another seed or prefix is needed).
    """
    wall0, cpu0 = time.perf_counter(), time.process_time()
    codes = [config.subject_code(i) for i in range(config.subjects)]
    taken = db.scalars(sa.select(Subject.code).where(Subject.code.in_(codes))).all()
    if taken:
        raise CohortError(f"subject {taken[0]} already exists: choose another --seed or --prefix")
    if workers < 1:
        raise CohortError(f"--workers must be ≥ 1, got {workers}")
    if workers > 1 and device is not None:
        raise CohortError("a cohort on a device other than the default runs with --workers 1")
    device = device if device is not None else load_default_device()
    rng = random.Random(config.seed)
    # Every random draw happens here, in subject order, so the cohort does not depend on how
    # many processes simulate it.
    plans = []
    for code in codes:
        profile = sample_profile(rng)
        tasks = plan_tasks(config.tasks, rng)
        plans.append((code, profile, tasks, rng.getrandbits(32)))
    subject_ids: list[int] = []
    session_ids: list[int] = []
    statuses: dict[str, int] = {}
    simulated_s = 0.0
    agreements = 0
    with contextlib.ExitStack() as stack:
        pool = None
        if workers > 1:
            pool = stack.enter_context(
                ProcessPoolExecutor(min(workers, len(plans)), mp_context=get_context("spawn"))
            )
        futures = (
            [pool.submit(_simulate_all, profile, tasks, seed, config.task_s, config.period_s)
             for _, profile, tasks, seed in plans]
            if pool is not None
            else None
        )  # fmt: skip
        for n, (code, profile, tasks, seed) in enumerate(plans):
            subject = Subject(
                code=code,
                sex="unknown",
                affected_side="none",
                diagnosis="virtual patient (synthetic cohort)",
                notes=f"simulated by helrr simulate cohort, seed {config.seed}",
            )
            db.add(subject)
            db.flush()
            runs: Iterable[SimulatedTask] = (
                futures[n].result()
                if futures is not None
                else simulate_subject(
                    profile,
                    tasks,
                    seed=seed,
                    task_s=config.task_s,
                    period_s=config.period_s,
                    device=device,
                )
            )
            for done, sim in enumerate(runs, start=1):
                row = store_task(
                    db, subject=subject, therapist=therapist, sim=sim, started_at=now()
                )
                session_ids.append(row.id)
                statuses[row.status] = statuses.get(row.status, 0) + 1
                simulated_s += sim.summary.active_s
                agreements += sim.answer.score == noise_free_score(sim.answer)
                if progress is not None:
                    progress(code, done, len(tasks))
            record_audit(
                db,
                actor=SYSTEM_ACTOR,
                action="cohort.simulate",
                object_type="subject",
                object_id=subject.id,
                detail={"code": code, "tasks": len(tasks), "seed": config.seed,
                        "task_s": config.task_s, "period_s": config.period_s},
            )  # fmt: skip
            db.commit()
            subject_ids.append(subject.id)
            logger.info("cohort subject %s: %d synthetic sessions stored", code, len(tasks))
    return CohortReport(
        subject_ids=tuple(subject_ids),
        subject_codes=tuple(codes),
        session_ids=tuple(session_ids),
        statuses=statuses,
        simulated_s=simulated_s,
        noise_free_agreement=agreements / len(session_ids) if session_ids else math.nan,
        wall_s=time.perf_counter() - wall0,
        cpu_s=time.process_time() - cpu0,
    )
