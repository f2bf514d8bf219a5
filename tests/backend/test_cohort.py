from __future__ import annotations

import collections
import datetime as dt
import json
import logging
import random
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.cohort import (
    ANSWER_CUTS,
    COHORT_USERNAME,
    SWEEP_LEVELS,
    CohortConfig,
    CohortError,
    SimulatedTask,
    ensure_cohort_user,
    noise_free_score,
    plan_tasks,
    run_cohort,
    simulate_subject,
    store_task,
    sweep_tasks,
)
from backend.models import AuditEvent, Questionnaire, Subject, TelemetryChunk, TrainingSession
from backend.participation_service import session_records
from backend.schemas.sessions import session_spec
from backend.telemetry_store import iter_chunks, verify_session
from controller.fpvc import DEFAULT_PARAMS
from controller.robot.patient import PatientProfile
from helrr.cli import main
from participation.dataset import build_dataset
from tests.factories import make_subject

TASK_S = 10.0


def _hash(secret: str) -> str:
    return f"not-a-login:{len(secret)}"


# -- planning -----------------------------------------------------------------------------------


def test_the_sweep_is_the_papers_30_tasks_one_parameter_at_a_time() -> None:
    tasks = sweep_tasks()
    assert len(tasks) == 30
    assert collections.Counter(t.mode for t in tasks) == {"motomed": 15, "cpm": 15}
    for task in tasks:
        changed = {
            name
            for name in SWEEP_LEVELS
            if getattr(task.params, name) != getattr(DEFAULT_PARAMS, name)
        }
        assert changed <= {task.varied}
        assert getattr(task.params, task.varied) in SWEEP_LEVELS[task.varied]
    for mode in ("motomed", "cpm"):
        for name, levels in SWEEP_LEVELS.items():
            swept = sorted(getattr(t.params, name) for t in tasks
                           if t.mode == mode and t.varied == name)  # fmt: skip
            assert swept == sorted(levels)
    assert SWEEP_LEVELS["k_l_mm_per_n_s"][2] == DEFAULT_PARAMS.k_l_mm_per_n_s
    assert SWEEP_LEVELS["f_i_n"][-1] == 18.0  # the paper's largest F_i


def test_plans_shuffle_whole_sweeps() -> None:
    plan = plan_tasks(45, random.Random(1))
    first, rest = plan[:30], plan[30:]
    assert sorted(map(repr, first)) == sorted(map(repr, sweep_tasks()))
    assert len(set(map(repr, rest))) == 15
    assert list(first) != list(sweep_tasks())
    assert plan == plan_tasks(45, random.Random(1))
    with pytest.raises(CohortError, match="--tasks must be ≥ 1"):
        plan_tasks(0, random.Random(1))


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"subjects": 0}, "--subjects must be in 1..100"),
        ({"tasks": 301}, "--tasks must be in 1..300"),
        ({"task_s": 5.0}, "--task-seconds must be in 10..600"),
        ({"period_s": 0.003}, "--period must be 0.002, 0.005 or 0.01"),
        ({"code_prefix": "S M"}, "--prefix must be letters"),
    ],
)
def test_bad_cohort_options_name_the_option(options: dict[str, object], message: str) -> None:
    with pytest.raises(CohortError, match=message):
        CohortConfig(**options)  # type: ignore[arg-type]


# -- simulated sessions stored ------------------------------------------------------------------


@pytest.fixture(scope="module")
def two_tasks() -> list[SimulatedTask]:
    tasks = [sweep_tasks()[0], sweep_tasks()[20]]  # MOTomed k_l 5; CPM F_i 18
    return list(simulate_subject(PatientProfile(), tasks, seed=3, task_s=TASK_S))


def test_noise_free_score_uses_the_patients_own_cuts(two_tasks: list[SimulatedTask]) -> None:
    for sim in two_tasks:
        hidden = sim.answer.hidden
        assert sim.answer.score == 1 + sum(1 for cut in ANSWER_CUTS if hidden.latent > cut)
        expected = 1 + sum(1 for cut in ANSWER_CUTS if hidden.latent - hidden.noise > cut)
        assert noise_free_score(sim.answer) == expected


def test_a_simulated_task_is_a_whole_session(two_tasks: list[SimulatedTask]) -> None:
    motomed, cpm = two_tasks
    assert (motomed.task.mode, cpm.task.mode) == ("motomed", "cpm")
    for sim in two_tasks:
        assert sim.summary.reason == "program complete"
        assert sim.summary.active_s == pytest.approx(TASK_S, abs=0.02)
        assert sim.summary.features is not None
        assert 1 <= sim.answer.score <= 5
        assert sum(c.n_samples for c in sim.chunks) == sim.summary.samples
        assert [c.seq for c in sim.chunks] == list(range(len(sim.chunks)))
        assert sim.spec.period_s == 0.01


def test_stored_task_keeps_telemetry_summary_and_answer(
    db: Session, two_tasks: list[SimulatedTask]
) -> None:
    subject = make_subject(db)
    user = ensure_cohort_user(db, _hash)
    assert ensure_cohort_user(db, _hash).id == user.id
    assert not user.active and user.username == COHORT_USERNAME

    start = dt.datetime(2026, 1, 5, 9, 0, tzinfo=dt.UTC)
    rows = [store_task(db, subject=subject, therapist=user, sim=s, started_at=start)
            for s in two_tasks]  # fmt: skip
    db.commit()
    for row, sim in zip(rows, two_tasks, strict=True):
        db.refresh(row)
        assert row.synthetic and row.status == "completed"
        assert row.telemetry_complete is True and row.checksum is not None
        assert row.n_samples == sim.summary.samples
        assert verify_session(db=db, session_id=row.id, deep=True).complete
        stored = np.concatenate(
            [cols["mcf_filtered_n"] for _, cols in iter_chunks(db=db, session_id=row.id)]
        )
        original = np.concatenate([c.to_arrays()["mcf_filtered_n"] for c in sim.chunks])
        np.testing.assert_array_equal(stored, original)
        features = sim.summary.features
        assert features is not None
        assert row.summary is not None
        assert row.summary["mav_n"] == features.mav_n and row.summary["zc"] == features.zc
        assert row.params_at_start == sim.task.params.model_dump(mode="json")
        assert session_spec(row).params == sim.task.params  # the spec reads back
        answer = db.scalar(sa.select(Questionnaire).where(Questionnaire.session_id == row.id))
        assert answer is not None
        assert (answer.feeling, answer.score) == (sim.answer.feeling, sim.answer.score)
        # Nothing of the patient's hidden reasoning is stored.
        text = json.dumps(row.summary) + (answer.comment or "")
        assert "latent" not in text and "preferred" not in text and "effort_ratio" not in text
    assert rows[1].direction is None and rows[0].direction == "ccw"


def test_run_cohort_stores_subjects_sessions_and_records(
    db: Session,
) -> None:
    user = ensure_cohort_user(db, _hash)
    seen: list[tuple[str, int, int]] = []
    config = CohortConfig(subjects=2, tasks=2, seed=9, task_s=TASK_S)
    report = run_cohort(db, config, therapist=user, progress=lambda *a: seen.append(a))
    assert report.subject_codes == ("SIM-9-01", "SIM-9-02")
    assert seen == [("SIM-9-01", 1, 2), ("SIM-9-01", 2, 2), ("SIM-9-02", 1, 2),
                    ("SIM-9-02", 2, 2)]  # fmt: skip
    assert len(report.session_ids) == 4 and report.statuses == {"completed": 4}
    assert report.simulated_s == pytest.approx(4 * TASK_S, abs=0.1)
    assert report.sessions_per_s > 0.0
    assert 0.0 <= report.noise_free_agreement <= 1.0
    assert json.loads(json.dumps(report.as_dict()))["sessions"] == 4
    assert db.scalar(sa.select(sa.func.count()).select_from(TrainingSession)) == 4
    assert db.scalar(sa.select(sa.func.count()).select_from(TelemetryChunk)) > 0
    audits = db.scalars(sa.select(AuditEvent).where(AuditEvent.action == "cohort.simulate"))
    assert len(list(audits)) == 2
    records = session_records(db, synthetic=True)
    assert [r.subject for r in records] == ["SIM-9-01"] * 2 + ["SIM-9-02"] * 2
    assert all(r.score is not None and r.mav_n > 0.0 for r in records)
    assert session_records(db, synthetic=False) == []
    first = db.scalar(sa.select(Subject.id).where(Subject.code == "SIM-9-01"))
    assert first is not None
    assert len(session_records(db, subject_ids=[first])) == 2
    with pytest.raises(CohortError, match="subject SIM-9-01 already exists"):
        run_cohort(db, config, therapist=user)


@pytest.mark.slow
def test_worker_processes_make_the_same_cohort(db: Session) -> None:
    user = ensure_cohort_user(db, _hash)
    serial = CohortConfig(subjects=2, tasks=1, seed=4, task_s=TASK_S)
    parallel = CohortConfig(subjects=2, tasks=1, seed=4, task_s=TASK_S, code_prefix="PAR")
    run_cohort(db, serial, therapist=user)
    run_cohort(db, parallel, therapist=user, workers=2)
    records = session_records(db)
    by_code = {r.subject: (r.mav_n, r.zc, r.score, r.mode) for r in records}
    assert by_code["SIM-4-01"] == by_code["PAR-4-01"]
    assert by_code["SIM-4-02"] == by_code["PAR-4-02"]
    assert by_code["SIM-4-01"] != by_code["SIM-4-02"]
    with pytest.raises(CohortError, match="--workers must be ≥ 1"):
        run_cohort(db, CohortConfig(seed=99), therapist=user, workers=0)


def test_unanswered_and_unfinished_sessions_are_not_training_data(
    db: Session, two_tasks: list[SimulatedTask]
) -> None:

    subject = make_subject(db, code="S-REAL")
    user = ensure_cohort_user(db, _hash)
    now = dt.datetime.now(dt.UTC)
    answered, other = (store_task(db, subject=subject, therapist=user, sim=s, started_at=now)
                       for s in two_tasks)  # fmt: skip
    db.execute(sa.delete(Questionnaire).where(Questionnaire.session_id == other.id))
    db.commit()
    records = session_records(db)
    assert [r.session_id for r in records] == [answered.id, other.id]
    assert records[1].score is None
    assert [r.session_id for r in build_dataset(records).records] == [answered.id]
    other.status = "fault"
    db.commit()
    assert [r.session_id for r in session_records(db)] == [answered.id]


# -- the paper's §3.3 trends in the stored features ---------------------------------------------


@pytest.fixture(scope="module")
def sweep_runs() -> list[SimulatedTask]:
    return list(simulate_subject(PatientProfile(), sweep_tasks(), seed=4, task_s=20.0))


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


@pytest.mark.slow
def test_stored_features_show_the_papers_trends(
    db: Session, sweep_runs: list[SimulatedTask]
) -> None:
    """MAV, RMS and VAR rise as k_l falls, as F_i rises and as V_lm falls; ZC ≈ 2 per cycle."""

    subject = make_subject(db, code="SIM-TRENDS")
    user = ensure_cohort_user(db, _hash)
    for sim in sweep_runs:
        store_task(db, subject=subject, therapist=user, sim=sim, started_at=dt.datetime.now(dt.UTC))
    db.commit()
    records = session_records(db, subject_ids=[subject.id])
    assert len(records) == 30
    rows = db.scalars(sa.select(TrainingSession).order_by(TrainingSession.id)).all()
    varied = {row.id: sim.task.varied for row, sim in zip(rows, sweep_runs, strict=True)}
    sign = {"k_l_mm_per_n_s": -1.0, "f_i_n": 1.0, "v_lm_mm_s": -1.0}
    for mode in ("motomed", "cpm"):
        for name, direction in sign.items():
            group = sorted(
                (r for r in records if r.mode == mode and varied[int(r.session_id)] == name),
                key=lambda r: getattr(r, name),
            )
            level = np.array([getattr(r, name) for r in group])
            assert level.tolist() == sorted(SWEEP_LEVELS[name])
            for feature in ("mav_n", "rms_n", "var_n2"):
                values = np.array([getattr(r, feature) for r in group])
                label = f"{mode} {feature} vs {name}: {values.round(2).tolist()}"
                assert direction * _spearman(level, values) >= 0.9, label
                # The hardest level takes clearly more force than the easiest.
                ordered = values if direction > 0 else values[::-1]
                easiest, hardest = ordered[0], ordered[-1]
                assert hardest > 1.2 * easiest, label
    for row in rows:
        assert row.summary is not None
        cycles, zc = row.summary["active_cycles"], row.summary["zc"]
        assert cycles >= 2
        assert 2 * cycles - 1 <= zc <= 2 * cycles + 2, (row.id, cycles, zc)


# -- the command line ---------------------------------------------------------------------------


@pytest.fixture
def cli_env(db_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setenv("DATABASE_URL", db_url)
    monkeypatch.setenv("HELRR_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("HELRR_ARGON2_TIME_COST", "1")
    monkeypatch.setenv("HELRR_ARGON2_MEMORY_KIB", "8")
    monkeypatch.setenv("HELRR_ARGON2_PARALLELISM", "1")
    levels = {name: logging.getLogger(name).level for name in ("alembic", "controller")}
    yield
    # The commands quiet these loggers for the process; give the other tests theirs back.
    for name, level in levels.items():
        logging.getLogger(name).setLevel(level)


def test_cli_simulate_then_evaluate(
    cli_env: None, capsys: pytest.CaptureFixture[str], db: Session
) -> None:
    argv = ["simulate", "cohort", "--subjects", "1", "--tasks", "8", "--seed", "2",
            "--task-seconds", str(TASK_S)]  # fmt: skip
    assert main([*argv, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["sessions"] == 8 and report["subjects"][0]["code"] == "SIM-2-01"
    assert report["sessions_per_s"] > 0
    assert main(["participation", "evaluate", "--json", "--folds", "2", "--repeats", "2",
                 "--models", "ordinal,majority,ridge"]) == 0  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    assert out["data"]["sessions"] == 8
    assert [(r["subject"], r["model"]) for r in out["rows"]] == [
        (subject, model) for subject in ("SIM-2-01", "pooled")
        for model in ("ordinal", "majority", "ridge")
    ]  # fmt: skip
    row = out["rows"][0]
    assert row["n_sessions"] == 8 and row["repeats"] == 2
    assert row["within_025"]["low"] <= row["within_025"]["value"] <= row["within_025"]["high"]
    assert main(["participation", "evaluate", "--json", "--folds", "2", "--repeats", "1",
                 "--models", "majority,ridge", "--no-pooled", "--nested", "1"]) == 0  # fmt: skip
    selection = json.loads(capsys.readouterr().out)["selection"]["SIM-2-01"]
    assert selection["chosen"] in {"majority", "ridge"}
    assert sum(selection["choices"].values()) == 2  # one choice per outer fold
    assert selection["optimism_mae"] == pytest.approx(
        selection["nested"]["mae"]["value"] - selection["non_nested"]["mae"]["value"]
    )
    assert main(["participation", "evaluate", "--folds", "2", "--repeats", "1",
                 "--models", "majority", "--no-pooled"]) == 0  # fmt: skip
    table = capsys.readouterr().out
    assert "| SIM-2-01 | majority | 8 |" in table and "pooled" not in table.split("\n", 2)[2]
    assert main(["participation", "recommend", "--subject", "SIM-2-01", "--mode", "cpm",
                 "--model", "ridge", "--json"]) == 0  # fmt: skip
    suggestion = json.loads(capsys.readouterr().out)
    assert suggestion["suggestion"] is True and suggestion["mode"] == "cpm"


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["simulate", "cohort", "--subjects", "0"], "--subjects must be in 1..100"),
        (["participation", "evaluate", "--models", "svm"], "unknown model 'svm'"),
        (["participation", "evaluate", "--folds", "1"], "folds must be ≥ 2"),
        (["participation", "evaluate", "--nested", "-1"], "--nested must be ≥ 0"),
        (["participation", "evaluate"], "no subject has the 6 sessions"),
        (["participation", "recommend", "--subject", "NOPE", "--mode", "cpm"],
         "--subject: no subject with code 'NOPE'"),
    ],
)  # fmt: skip
def test_cli_bad_input_is_one_line(
    cli_env: None, capsys: pytest.CaptureFixture[str], argv: list[str], needle: str
) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1
