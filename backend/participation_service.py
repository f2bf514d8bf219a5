"""The participation model in the backend: records from the database, training versions in a
worker process, predictions for every completed session, recommendations.

**Records.** :func:`session_records` turns stored sessions into
``participation.dataset.SessionRecord``: the features of the summary the controller sent
(Eq. 21 on the filtered MCF of the active phase), the parameters the session started with, the
mode, the subject's code, and the questionnaire score if it was answered. Only completed
sessions with features count: a faulted or aborted session's features are those of a fragment.
Nothing else of a questionnaire is read (for synthetic sessions nothing of the virtual
patient's reasoning is stored at all).

**Versions.** :func:`start_training` adds a ``participation_models`` row (status "training",
version = the scope's last + 1), and :class:`ParticipationService` runs :func:`train_version`
on it in a worker process, one job at a time: cross-validation is CPU-bound Python, and the
server's event loop (live telemetry fan-out) must not share a GIL with it. The job writes its
``progress`` to the row as it goes, then the evaluation of PSO-BP and every baseline
(``participation.evaluate``, :data:`PRODUCT_REPEATS` × repeated 3-fold), the model
cross-validation chose (lowest MAE: :func:`participation.evaluate.best_model`), and that
model's prediction for every completed session of the scope, answered or not
(``participation_predictions``). The error reported for the chosen model is measured by nested
cross-validation (``participation.selection``: the choice made again inside every outer
training fold, :data:`NESTED_REPEATS` repeats), beside the optimistic non-nested figure of the
folds that chose it (``evaluation["selection"]``). A version whose row has not moved for
:data:`STALE_AFTER_S` (its worker died with the server) reads as failed.

**Recommendations.** :func:`recommend_for_subject` refits the subject's chosen model on its
answered sessions and searches the parameters of its next session
(``participation.recommend``).
"""

from __future__ import annotations

import datetime as dt
import logging
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from multiprocessing import get_context
from typing import Any, Final

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.models import (
    ParticipationModel,
    ParticipationPrediction,
    ParticipationScope,
    Questionnaire,
    SessionStatus,
    Subject,
    TrainingSession,
    User,
    utcnow,
)
from controller.fpvc import DEFAULT_PARAMS, FPVCParams
from participation.dataset import (
    Dataset,
    Mode,
    SessionRecord,
    build_dataset,
    prediction_dataset,
)
from participation.evaluate import (
    CVConfig,
    Evaluation,
    EvaluationRow,
    cross_validate,
    default_models,
    make_models,
    summarise,
)
from participation.recommend import Recommendation, recommend
from participation.selection import choose_by_mae, estimate_selection, nested_minimum

__all__ = [
    "NESTED_REPEATS",
    "PRODUCT_REPEATS",
    "STALE_AFTER_S",
    "ParticipationService",
    "TrainingError",
    "latest_version",
    "mark_stale",
    "recommend_for_subject",
    "session_records",
    "start_training",
    "train_version",
]

logger = logging.getLogger(__name__)

PRODUCT_REPEATS: Final = 5
"""Cross-validation repeats of a product training (the README's table uses 10)."""
NESTED_REPEATS: Final = 2
"""Outer repeats of the nested cross-validation that measures the chosen model's error."""
_EVALUATION_SHARE: Final = 0.6
"""Fraction of the progress bar the plain cross-validation takes; nested CV the rest."""

STALE_AFTER_S: Final = 600.0
"""A version training without a progress write for this long is taken as interrupted, s."""

_PROGRESS_EVERY_S: Final = 0.5
_FEATURE_KEYS: Final = ("mav_n", "rms_n", "var_n2", "zc")
_SEED: Final = 0


class TrainingError(ValueError):
    """A version that cannot be trained or used (too few answered sessions, none trained)."""


# -- records ------------------------------------------------------------------------------------


def _record(row: TrainingSession, code: str, score: int | None) -> SessionRecord | None:
    summary: dict[str, Any] = row.summary or {}
    values = [summary.get(key) for key in _FEATURE_KEYS]
    if any(v is None for v in values) or not all(
        isinstance(v, int | float) and v > 0 for v in values[:3]
    ):
        return None
    params = row.params_at_start
    try:
        return SessionRecord(
            session_id=row.id,
            subject=code,
            mode=row.mode,
            mav_n=float(summary["mav_n"]),
            rms_n=float(summary["rms_n"]),
            var_n2=float(summary["var_n2"]),
            zc=int(summary["zc"]),
            k_l_mm_per_n_s=float(params["k_l_mm_per_n_s"]),
            f_i_n=float(params["f_i_n"]),
            v_lm_mm_s=float(params["v_lm_mm_s"]),
            score=score,
            active_s=summary.get("active_s", summary.get("duration_s")),
        )
    except (KeyError, TypeError, ValueError) as exc:
        logger.warning("session %s: unusable summary or parameters (%s): skipped", row.id, exc)
        return None


def session_records(
    db: Session,
    *,
    subject_ids: Sequence[int] | None = None,
    synthetic: bool | None = None,
    statuses: Sequence[SessionStatus] = ("completed",),
) -> list[SessionRecord]:
    """Records of the stored sessions with features, answered or not, by subject then id.

    Args:
        db: the database session.
        subject_ids: only these subjects (None: all).
        synthetic: only synthetic (True) or only real (False) sessions; None: both.
        statuses: session statuses that count (default: completed only).
    """
    query = (
        sa.select(TrainingSession, Subject.code, Questionnaire.score)
        .join(Subject, Subject.id == TrainingSession.subject_id)
        .outerjoin(Questionnaire, Questionnaire.session_id == TrainingSession.id)
        .where(TrainingSession.status.in_(list(statuses)))
        .order_by(TrainingSession.subject_id, TrainingSession.id)
    )
    if subject_ids is not None:
        query = query.where(TrainingSession.subject_id.in_(list(subject_ids)))
    if synthetic is not None:
        query = query.where(TrainingSession.synthetic.is_(synthetic))
    records = []
    for row, code, score in db.execute(query):
        record = _record(row, code, score)
        if record is not None:
            records.append(record)
    return records


# -- versions -----------------------------------------------------------------------------------


def _scope_filter(subject_id: int | None) -> sa.ColumnElement[bool]:
    if subject_id is None:
        return ParticipationModel.scope == "pooled"
    return ParticipationModel.subject_id == subject_id


def start_training(
    db: Session, *, subject: Subject | None, user: User | None, include_synthetic: bool = True
) -> ParticipationModel:
    """A new version of the subject's model (None: the pooled one), status "training"
    (flushed, not committed); hand its id to :meth:`ParticipationService.submit`."""
    subject_id = None if subject is None else subject.id
    last = db.scalar(
        sa.select(sa.func.max(ParticipationModel.version)).where(_scope_filter(subject_id))
    )
    row = ParticipationModel(
        scope="pooled" if subject is None else "subject",
        subject_id=subject_id,
        version=(last or 0) + 1,
        status="training",
        include_synthetic=include_synthetic,
        created_by_id=None if user is None else user.id,
        message="queued",
    )
    db.add(row)
    db.flush()
    return row


def latest_version(
    db: Session, subject_id: int | None, *, ready: bool = False
) -> ParticipationModel | None:
    """The scope's newest version (only "ready" ones with ``ready``), or None."""
    query = sa.select(ParticipationModel).where(_scope_filter(subject_id))
    if ready:
        query = query.where(ParticipationModel.status == "ready")
    return db.scalar(query.order_by(ParticipationModel.version.desc()).limit(1))


def mark_stale(db: Session, row: ParticipationModel, now: dt.datetime) -> bool:
    """Mark a version failed if it stopped training without a word (flushed); True if it did."""
    if row.status != "training" or (now - row.updated_at).total_seconds() < STALE_AFTER_S:
        return False
    row.status = "failed"
    row.message = f"interrupted: no progress for {STALE_AFTER_S / 60:.0f} min (server stopped?)"
    row.finished_at = now
    db.flush()
    return True


def _evaluate_with_progress(
    data_scope: str, data: Dataset, report: Callable[[float, str], None], repeats: int
) -> Evaluation:
    """Cross-validate every candidate on ``data``, reporting the fraction of fits done."""
    config = CVConfig(repeats=repeats, seed=_SEED)
    models = default_models(_SEED)
    rows = []
    for i, model in enumerate(models):

        def fold_done(done: int, total: int, i: int = i, name: str = model.name) -> None:
            report((i + done / total) / len(models), f"cross-validating {name}")

        result = cross_validate(model, data, config, progress=fold_done)
        scope: ParticipationScope = "pooled" if data_scope == "pooled" else "subject"
        rows.append(EvaluationRow(model.name, scope, data_scope, summarise(result, config)))
    return Evaluation(tuple(rows), config, {m.name: type(m).__name__ for m in models})


def train_version(
    database_url: str,
    model_id: int,
    repeats: int = PRODUCT_REPEATS,
    nested_repeats: int = NESTED_REPEATS,
) -> None:
    """Train version ``model_id`` (the job the worker process runs; see the module docstring).

    Writes progress, then the result or the reason it failed, to the version's row;
    ``repeats`` is the number of cross-validation repeats, ``nested_repeats`` the outer
    repeats of the nested cross-validation.
    """
    from backend.db import make_engine, make_session_factory  # noqa: PLC0415 - worker side

    engine = make_engine(database_url, poolclass=sa.pool.NullPool)
    factory = make_session_factory(engine)
    try:
        with factory() as db:
            row = db.get(ParticipationModel, model_id)
            if row is None:
                logger.error("participation model %s vanished before training", model_id)
                return
            try:
                _train(db, row, repeats, nested_repeats)
            except Exception as exc:
                db.rollback()
                row = db.get(ParticipationModel, model_id)
                if row is None:
                    raise
                row.status = "failed"
                row.message = " ".join(str(exc).split())[:500] or type(exc).__name__
                row.finished_at = row.updated_at = utcnow()
                db.commit()
                if not isinstance(exc, ValueError):
                    logger.exception("participation model %s failed", model_id)
                    raise
                logger.info("participation model %s not trained: %s", model_id, row.message)
    finally:
        engine.dispose()


def _train(db: Session, row: ParticipationModel, repeats: int, nested_repeats: int) -> None:
    subject_ids = None if row.subject_id is None else [row.subject_id]
    synthetic = None if row.include_synthetic else False
    records = session_records(db, subject_ids=subject_ids, synthetic=synthetic)
    data = build_dataset(records)
    scope = "pooled"
    if row.subject_id is not None:
        code = db.scalar(sa.select(Subject.code).where(Subject.id == row.subject_id))
        scope = code or str(row.subject_id)
    needed = 2 * CVConfig().folds
    if len(data) < needed:
        raise TrainingError(
            f"{len(data)} completed sessions with a questionnaire; training needs at least {needed}"
        )
    last_write = 0.0

    def report(fraction: float, message: str) -> None:
        nonlocal last_write
        now = time.monotonic()
        if now - last_write < _PROGRESS_EVERY_S:
            return
        last_write = now
        row.progress = min(fraction, 0.99)
        row.message = message
        row.updated_at = utcnow()
        db.commit()

    row.n_sessions = len(data)
    report(0.0, "cross-validating")
    evaluation = _evaluate_with_progress(
        scope, data, lambda f, m: report(_EVALUATION_SHARE * f, m), repeats
    )
    scored = [(r.summary.metrics["mae"].value, r.model) for r in evaluation.rows]
    mae, chosen = choose_by_mae(scored)
    chosen_row = next(r for r in evaluation.rows if r.model == chosen)

    def nested_done(done: int, total: int) -> None:
        share = _EVALUATION_SHARE + (1.0 - _EVALUATION_SHARE) * done / total
        report(share, "nested cross-validation of the choice")

    selection: dict[str, Any]
    nested_mae: float | None = None
    if len(data) >= nested_minimum(CVConfig().folds):
        estimate = estimate_selection(
            chosen,
            chosen_row.summary,
            default_models(_SEED),
            data,
            CVConfig(repeats=nested_repeats, seed=_SEED),
            progress=nested_done,
        )
        selection = estimate.as_dict()
        nested_mae = estimate.nested.metrics["mae"].value
    else:
        selection = {
            "chosen": chosen,
            "nested": None,
            "reason": f"{len(data)} sessions: nested cross-validation needs at least "
            f"{nested_minimum(CVConfig().folds)}",
        }
    model = make_models([chosen], seed=_SEED)[0]
    predictor = model.fit(data)
    everything = prediction_dataset(records)
    predicted = predictor.predict(everything)
    trained_ids = {r.session_id for r in data.records}
    db.execute(sa.delete(ParticipationPrediction).where(ParticipationPrediction.model_id == row.id))
    for record, value in zip(everything.records, predicted.tolist(), strict=True):
        db.add(
            ParticipationPrediction(
                model_id=row.id,
                session_id=int(record.session_id),
                predicted_score=float(min(max(value, 1.0), 5.0)),
                in_training=record.session_id in trained_ids,
            )
        )
    row.evaluation = {**evaluation.as_dict(), "selection": selection}
    row.chosen_model = chosen
    row.training = {
        "session_ids": sorted(int(i) for i in trained_ids),
        "seed": _SEED,
        "cv_mae": mae,
        "nested_cv_mae": nested_mae,
        "inputs": list(model.inputs),
        "repeats": repeats,
    }
    row.status = "ready"
    row.progress = 1.0
    if nested_mae is None:
        row.message = (
            f"chose {chosen} (cross-validated MAE {mae:.2f} on the folds that chose it; too few"
            " sessions for the nested estimate of new sessions)"
        )
    else:
        row.message = (
            f"chose {chosen}: expected MAE {nested_mae:.2f} on new sessions (nested"
            f" cross-validation; {mae:.2f} on the folds that chose it)"
        )
    row.finished_at = row.updated_at = utcnow()
    db.commit()
    logger.info("participation model %s (%s v%s): %s", row.id, scope, row.version, row.message)


class ParticipationService:
    """Runs training jobs one at a time, in a worker process (``use_process``) or a thread.

    Args:
        database_url: the database the jobs read and write (the worker opens its own engine).
        use_process: a spawned worker process (default); a thread is for tests and tools.
        repeats: cross-validation repeats of each training.
        nested_repeats: outer repeats of the nested cross-validation of the choice.
    """

    def __init__(
        self,
        database_url: str,
        *,
        use_process: bool = True,
        repeats: int = PRODUCT_REPEATS,
        nested_repeats: int = NESTED_REPEATS,
    ) -> None:
        self.database_url = database_url
        self.use_process = use_process
        self.repeats = repeats
        self.nested_repeats = nested_repeats
        self._executor: Executor | None = None
        self._futures: dict[int, Future[None]] = {}

    def _pool(self) -> Executor:
        if self._executor is None:
            self._executor = (
                ProcessPoolExecutor(1, mp_context=get_context("spawn"))
                if self.use_process
                else ThreadPoolExecutor(1, thread_name_prefix="participation")
            )
        return self._executor

    def submit(self, model_id: int) -> Future[None]:
        """Queue the training of version ``model_id``."""
        future = self._pool().submit(
            train_version, self.database_url, model_id, self.repeats, self.nested_repeats
        )
        self._futures[model_id] = future
        future.add_done_callback(lambda done: self._finished(model_id, done))
        return future

    def _finished(self, model_id: int, future: Future[None]) -> None:
        self._futures.pop(model_id, None)
        if future.cancelled():
            return
        exc = future.exception()
        if exc is not None:
            # The worker itself died (or failed before it could write): say so on the row.
            logger.error("participation training of model %s ended with %r", model_id, exc)
            self._fail(model_id, f"training crashed: {type(exc).__name__}")

    def _fail(self, model_id: int, message: str) -> None:
        from backend.db import make_engine, make_session_factory  # noqa: PLC0415

        engine = make_engine(self.database_url, poolclass=sa.pool.NullPool)
        try:
            with make_session_factory(engine)() as db:
                row = db.get(ParticipationModel, model_id)
                if row is not None and row.status == "training":
                    row.status, row.message = "failed", message
                    row.finished_at = row.updated_at = utcnow()
                    db.commit()
        finally:
            engine.dispose()

    def wait(self, model_id: int, timeout_s: float | None = None) -> None:
        """Block until version ``model_id``'s job is done (no-op if none is queued)."""
        future = self._futures.get(model_id)
        if future is not None:
            future.exception(timeout=timeout_s)

    def shutdown(self) -> None:
        """Stop taking jobs; cancel queued ones and wait for the running one."""
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None


# -- recommendations ----------------------------------------------------------------------------


def _current_params(db: Session, subject_id: int, mode: Mode) -> FPVCParams:
    params = db.scalar(
        sa.select(TrainingSession.params_current)
        .where(
            TrainingSession.subject_id == subject_id,
            TrainingSession.mode == mode,
            TrainingSession.status == "completed",
        )
        .order_by(TrainingSession.id.desc())
        .limit(1)
    )
    if params is None:
        return DEFAULT_PARAMS
    try:
        return FPVCParams.model_validate(params)
    except ValueError:
        return DEFAULT_PARAMS


def recommend_for_subject(
    db: Session, subject: Subject, *, mode: Mode, target: float = 3.0
) -> tuple[Recommendation, ParticipationModel]:
    """Parameters for the subject's next ``mode`` session, with the latest ready version's
    chosen model refitted on the subject's answered sessions.

    The current parameters are those of the subject's last completed session in that mode
    (the defaults if none). The score model's own error — its cross-validated MAE, as an sd
    of MAE·√(π/2) — is part of the uncertainty.

    Raises:
        TrainingError: no ready version, or too few answered sessions.
    """
    version = latest_version(db, subject.id, ready=True)
    if version is None or version.chosen_model is None:
        raise TrainingError(
            f"subject {subject.code} has no trained participation model: train one first"
        )
    synthetic = None if version.include_synthetic else False
    data = build_dataset(session_records(db, subject_ids=[subject.id], synthetic=synthetic))
    model = make_models([version.chosen_model], seed=_SEED)[0]
    training = version.training or {}
    mae = float(training.get("cv_mae", 0.0))
    try:
        result = recommend(
            data,
            model,
            mode=mode,
            target=target,
            current=_current_params(db, subject.id, mode),
            model_error_sd=mae * math.sqrt(math.pi / 2.0),
            seed=_SEED,
        )
    except ValueError as exc:
        raise TrainingError(str(exc)) from exc
    return result, version
