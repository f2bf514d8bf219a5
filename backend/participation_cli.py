"""``helrr simulate cohort`` and ``helrr participation evaluate|recommend``.

- ``simulate cohort --subjects N --tasks M --seed S``: virtual patients through the paper's
  parameter sweeps, stored as synthetic sessions (``backend.cohort``); prints the subjects,
  the sessions and sessions/s.
- ``participation evaluate``: repeated cross-validation of PSO-BP and every baseline, per
  subject and pooled, on the stored sessions with a questionnaire (``participation.evaluate``);
  prints the table, or with ``--json`` one JSON object with a row per model and subject.
- ``participation figures --plots DIR``: the paper's Figs. 9–10 (features and score against
  k_l, F_i, V_lm per mode) and Fig. 11 (predicted against answered scores of held-out tasks)
  from the stored sessions, as PNG files (``backend.participation_figures``).
- ``participation recommend --subject CODE --mode M``: parameters for the subject's next
  session aiming at a target score, with the predicted score and its uncertainty.

The database comes from the settings (``DATABASE_URL`` …) and must be at the migration head.
Heavy imports happen inside the handlers, so ``helrr --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sqlalchemy.orm import Session

    from backend.settings import Settings
    from participation.base import Model
    from participation.dataset import Dataset
    from participation.evaluate import CVConfig, Evaluation
    from participation.selection import SelectionEstimate

#: participation.evaluate.MODEL_NAMES, spelled out so that `helrr --help` imports no numpy.
MODEL_CHOICES = ("pso-bp", "bp", "ridge", "knn", "boosting", "ordinal", "majority")


def add_commands(subparsers: Any) -> None:
    """Register ``simulate`` and ``participation`` on the ``helrr`` parser's subparsers."""
    simulate = subparsers.add_parser("simulate", help="simulated data (virtual patients)")
    kinds = simulate.add_subparsers(dest="simulate_command", metavar="KIND", required=True)
    cohort = kinds.add_parser(
        "cohort",
        help="virtual patients through the paper's parameter sweeps, stored as synthetic sessions",
    )
    cohort.add_argument("--subjects", type=int, default=3, help="virtual patients (default 3)")
    cohort.add_argument("--tasks", type=int, default=30, help="tasks per patient (default 30)")
    cohort.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    cohort.add_argument(
        "--task-seconds", type=float, default=60.0, help="active time per task, s (default 60)"
    )
    cohort.add_argument(
        "--period", type=float, default=0.01, help="control period, s (default 0.01)"
    )
    cohort.add_argument("--prefix", default="SIM", help="subject code prefix (default SIM)")
    cohort.add_argument(
        "--workers", type=int, default=1,
        help="processes simulating subjects in parallel (default 1; the cohort is the same)",
    )  # fmt: skip
    cohort.add_argument("--json", action="store_true", help="print one JSON object")
    cohort.set_defaults(handler=_simulate_cohort)

    participation = subparsers.add_parser(
        "participation", help="active participation model: evaluation, recommendations"
    )
    commands = participation.add_subparsers(
        dest="participation_command", metavar="COMMAND", required=True
    )
    evaluate = commands.add_parser(
        "evaluate", help="cross-validate PSO-BP and the baselines on the stored sessions"
    )
    _data_options(evaluate)
    evaluate.add_argument(
        "--models",
        default=",".join(MODEL_CHOICES),
        help=f"comma-separated models (default all: {','.join(MODEL_CHOICES)})",
    )
    evaluate.add_argument("--folds", type=int, default=3, help="K of K-fold (default 3)")
    evaluate.add_argument("--repeats", type=int, default=10, help="CV repeats (default 10)")
    evaluate.add_argument(
        "--seed", type=int, default=None,
        help="random seed (default 0; with --recommender 1000, a cohort never used for tuning)",
    )  # fmt: skip
    evaluate.add_argument(
        "--no-params",
        action="store_true",
        help="features only: leave k_l, F_i, V_lm out of the networks' inputs (4-9-1)",
    )
    evaluate.add_argument("--no-pooled", action="store_true", help="per-subject rows only")
    evaluate.add_argument(
        "--nested",
        type=int,
        default=0,
        metavar="REPEATS",
        help="also measure the lowest-MAE choice by nested cross-validation with REPEATS outer "
        "repeats (the error the product reports for the model it chose; default 0: off)",
    )
    evaluate.add_argument(
        "--recommender", action="store_true",
        help="instead: simulate a held-out cohort of virtual patients and compare three sessions "
        "with recommended parameters against three with the defaults (no database needed)",
    )  # fmt: skip
    evaluate.add_argument(
        "--patients", type=int, default=20, help="--recommender: virtual patients (default 20)"
    )
    evaluate.add_argument(
        "--mode", choices=("motomed", "cpm"), default="motomed",
        help="--recommender: the mode of the sweep and the follow-up sessions (default motomed)",
    )  # fmt: skip
    evaluate.add_argument(
        "--target", type=float, default=3.0, help="--recommender: score to aim at (default 3)"
    )
    evaluate.add_argument(
        "--workers", type=int, default=1, help="--recommender: processes (default 1)"
    )
    evaluate.add_argument(
        "--task-seconds", type=float, default=60.0,
        help="--recommender: active seconds per simulated session (default 60)",
    )  # fmt: skip
    evaluate.add_argument("--json", action="store_true", help="print one JSON object")
    evaluate.set_defaults(handler=_evaluate)

    figures = commands.add_parser(
        "figures",
        help="the paper's Figs. 9-11 from the stored sessions (PNG files)",
    )
    _data_options(figures)
    figures.add_argument("--plots", required=True, metavar="DIR", help="folder for the PNG files")
    figures.add_argument(
        "--model", default="pso-bp", choices=MODEL_CHOICES,
        help="the model of Fig. 11 (default pso-bp, the paper's)",
    )  # fmt: skip
    figures.add_argument("--seed", type=int, default=0, help="held-out split seed (default 0)")
    figures.set_defaults(handler=_figures)

    recommend = commands.add_parser(
        "recommend", help="FPVC parameters for a subject's next session, aiming at a score"
    )
    recommend.add_argument("--subject", required=True, help="the subject's code")
    recommend.add_argument("--mode", required=True, choices=("motomed", "cpm"))
    recommend.add_argument("--target", type=float, default=3.0, help="score to aim at (3)")
    recommend.add_argument(
        "--model",
        default=None,
        choices=MODEL_CHOICES,
        help="score model (default: the best by cross-validated MAE on the subject)",
    )
    recommend.add_argument(
        "--synthetic", choices=("include", "only", "exclude"), default="include",
        help="which sessions to learn from (default include)",
    )  # fmt: skip
    recommend.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    recommend.add_argument("--json", action="store_true", help="print one JSON object")
    recommend.set_defaults(handler=_recommend)


def _data_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--subject", action="append", default=None, metavar="CODE",
        help="only this subject (repeatable; default all)",
    )  # fmt: skip
    parser.add_argument(
        "--synthetic", choices=("include", "only", "exclude"), default="include",
        help="synthetic sessions: include (default), only, exclude",
    )  # fmt: skip


@contextmanager
def _database(args: argparse.Namespace) -> Iterator[tuple[Session, Settings]]:
    from backend.db import (  # noqa: PLC0415
        check_migrations_current,
        make_engine,
        make_session_factory,
    )
    from backend.settings import Settings  # noqa: PLC0415

    settings = Settings()
    engine = make_engine(settings.database_url)
    try:
        check_migrations_current(engine)
        with make_session_factory(engine)() as db:
            yield db, settings
    finally:
        engine.dispose()


def _quiet(args: argparse.Namespace) -> None:
    # Alembic logs each plugin it loads as it is imported, the loop every state change of every
    # simulated session: only -v should show those. Called before any heavy import.
    if not getattr(args, "verbose", False):
        logging.getLogger("alembic").setLevel(logging.WARNING)
        logging.getLogger("controller").setLevel(logging.WARNING)


def _fail(message: str) -> int:
    print(f"helrr: error: {message}", file=sys.stderr)
    return 1


def _simulate_cohort(args: argparse.Namespace) -> int:
    _quiet(args)
    from backend.cohort import CohortConfig, ensure_cohort_user, run_cohort  # noqa: PLC0415
    from backend.db import DatabaseError  # noqa: PLC0415
    from backend.security import hash_password, make_password_hasher  # noqa: PLC0415

    config = CohortConfig(
        subjects=args.subjects,
        tasks=args.tasks,
        seed=args.seed,
        task_s=args.task_seconds,
        period_s=args.period,
        code_prefix=args.prefix,
    )

    def progress(code: str, done: int, total: int) -> None:
        if not args.json:
            print(f"\r{code}: task {done}/{total}", end="" if done < total else "\n", flush=True)

    try:
        with _database(args) as (db, settings):
            hasher = make_password_hasher(settings)
            user = ensure_cohort_user(db, lambda secret: hash_password(hasher, secret))
            report = run_cohort(db, config, therapist=user, progress=progress, workers=args.workers)
    except DatabaseError as exc:
        return _fail(str(exc))
    if args.json:
        print(json.dumps(report.as_dict()))
        return 0
    statuses = ", ".join(f"{n} {status}" for status, n in sorted(report.statuses.items()))
    print(
        f"stored {len(report.session_ids)} synthetic sessions ({statuses}) of "
        f"{len(report.subject_codes)} virtual patients: {', '.join(report.subject_codes)}"
    )
    print(
        f"simulated {report.simulated_s:.0f} s of training in {report.wall_s:.1f} s wall: "
        f"{report.sessions_per_s:.2f} sessions/s"
    )
    print(
        f"{100 * report.noise_free_agreement:.0f} % of the answers are the score the patients "
        "would give without their answer noise: about the best exact-score accuracy a model "
        "can reach on this cohort"
    )
    return 0


def _synthetic_filter(choice: str) -> bool | None:
    return {"include": None, "only": True, "exclude": False}[choice]


def _load(db: Session, subject_codes: list[str] | None, synthetic: str) -> list[Any]:
    import sqlalchemy as sa  # noqa: PLC0415

    from backend.models import Subject  # noqa: PLC0415
    from backend.participation_service import session_records  # noqa: PLC0415

    subject_ids = None
    if subject_codes:
        rows = db.execute(
            sa.select(Subject.code, Subject.id).where(Subject.code.in_(subject_codes))
        )
        found = {code: subject_id for code, subject_id in rows}
        missing = [code for code in subject_codes if code not in found]
        if missing:
            raise ValueError(f"--subject: no subject with code {missing[0]!r}")
        subject_ids = list(found.values())
    return session_records(db, subject_ids=subject_ids, synthetic=_synthetic_filter(synthetic))


def _evaluate(args: argparse.Namespace) -> int:
    _quiet(args)
    if args.recommender:
        return _evaluate_recommender(args)
    if args.seed is None:
        args.seed = 0
    from backend.db import DatabaseError  # noqa: PLC0415
    from participation.dataset import build_dataset  # noqa: PLC0415
    from participation.evaluate import (  # noqa: PLC0415
        CVConfig,
        evaluate,
        format_table,
        make_models,
    )

    if args.nested < 0:
        raise ValueError(f"--nested must be ≥ 0 repeats, got {args.nested}")
    names = [name.strip() for name in args.models.split(",") if name.strip()]
    models = make_models(names, seed=args.seed, include_params=not args.no_params)
    config = CVConfig(folds=args.folds, repeats=args.repeats, seed=args.seed)
    try:
        with _database(args) as (db, _):
            records = _load(db, args.subject, args.synthetic)
    except DatabaseError as exc:
        return _fail(str(exc))
    data = build_dataset(records)

    def progress(model: str, subject: str) -> None:
        if not args.json:
            print(f"\rcross-validating {model} on {subject} ...{' ' * 20}", end="", flush=True,
                  file=sys.stderr)  # fmt: skip

    result = evaluate(data, models, config, pooled=not args.no_pooled, progress=progress)
    selections = (
        _nested_selections(result, data, models, config, repeats=args.nested, quiet=args.json)
        if args.nested
        else {}
    )
    if args.json:
        out = result.as_dict()
        out["data"] = {"sessions": len(data), "subjects": list(data.subjects),
                       "unanswered_skipped": len(records) - len(data)}  # fmt: skip
        if selections:
            out["selection"] = {scope: est.as_dict() for scope, est in selections.items()}
        print(json.dumps(out))
        return 0
    print("\r" + " " * 60 + "\r", end="", file=sys.stderr)
    print(
        f"{len(data)} answered sessions of {len(data.subjects)} subjects; "
        f"{config.repeats}× repeated {config.folds}-fold cross-validation, seed {config.seed}; "
        "95 % intervals: Wilson (accuracies), bootstrap (MAE)"
    )
    print(format_table(result))
    print("paper (Fig. 11, 10 test tasks per subject): within ±0.25: 60 %, 80 %, 70 %; "
          "within ±0.5: 100 %")  # fmt: skip
    if selections:
        print()
        print(format_selection_table(selections))
    return 0


def _evaluate_recommender(args: argparse.Namespace) -> int:
    from backend.recommender_eval import DEFAULT_SEED, evaluate_recommender  # noqa: PLC0415

    def progress(done: int, total: int) -> None:
        if not args.json:
            print(f"\rvirtual patient {done}/{total} ...", end="", flush=True, file=sys.stderr)

    result = evaluate_recommender(
        patients=args.patients,
        seed=DEFAULT_SEED if args.seed is None else args.seed,
        mode=args.mode,
        target=args.target,
        task_s=args.task_seconds,
        workers=args.workers,
        progress=progress,
    )
    if args.json:
        print(json.dumps(result.as_dict()))
        return 0
    print("\r" + " " * 40 + "\r", end="", file=sys.stderr)
    print(result.format())
    return 0


def _nested_selections(
    result: Evaluation,
    data: Dataset,
    models: Sequence[Model],
    config: CVConfig,
    *,
    repeats: int,
    quiet: bool,
) -> dict[str, SelectionEstimate]:
    """The lowest-MAE choice of every scope, measured by nested cross-validation."""
    from participation.evaluate import CVConfig  # noqa: PLC0415
    from participation.selection import choose_by_mae, estimate_selection  # noqa: PLC0415

    outer = CVConfig(folds=config.folds, repeats=repeats, seed=config.seed)
    out: dict[str, SelectionEstimate] = {}
    for scope in dict.fromkeys(row.subject for row in result.rows):
        rows = [row for row in result.rows if row.subject == scope]
        _, chosen = choose_by_mae([(r.summary.metrics["mae"].value, r.model) for r in rows])
        subset = data if scope == "pooled" else data.for_subject(scope)
        if not quiet:
            print(f"\rnested cross-validation on {scope} ...{' ' * 20}", end="", flush=True,
                  file=sys.stderr)  # fmt: skip
        summary = next(r.summary for r in rows if r.model == chosen)
        out[scope] = estimate_selection(chosen, summary, models, subset, outer)
    if not quiet:
        print("\r" + " " * 60 + "\r", end="", file=sys.stderr)
    return out


def format_selection_table(selections: dict[str, SelectionEstimate]) -> str:
    """A Markdown table of each scope's chosen model: non-nested and nested MAE."""
    lines = [
        "| subject | chosen (lowest CV MAE) | MAE, folds that chose it (optimistic) "
        "| MAE, nested CV (expected on new sessions) | optimism | outer-fold choices |",
        "|---|---|---|---|---|---|",
    ]
    for scope, est in selections.items():
        a, b = est.non_nested.metrics["mae"], est.nested.metrics["mae"]
        choices = ", ".join(f"{k} {v}" for k, v in sorted(est.choices.items()))
        lines.append(
            f"| {scope} | {est.chosen} | {a.value:.2f} ({a.low:.2f}–{a.high:.2f}) "
            f"| {b.value:.2f} ({b.low:.2f}–{b.high:.2f}) | {est.optimism_mae:+.2f} | {choices} |"
        )
    return "\n".join(lines)


def _figures(args: argparse.Namespace) -> int:
    _quiet(args)
    from pathlib import Path  # noqa: PLC0415

    from backend.db import DatabaseError  # noqa: PLC0415
    from backend.participation_figures import draw_figures  # noqa: PLC0415

    out_dir = Path(args.plots)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--plots: {out_dir} is a file, not a folder")
    try:
        with _database(args) as (db, _):
            records = _load(db, args.subject, args.synthetic)
    except DatabaseError as exc:
        return _fail(str(exc))
    try:
        written = draw_figures(
            records, out_dir, subjects=args.subject, model_name=args.model, seed=args.seed
        )
    except OSError as exc:
        return _fail(f"--plots: cannot write into {out_dir}: {exc.strerror or exc}")
    for path in written:
        print(path)
    return 0


def _recommend(args: argparse.Namespace) -> int:
    _quiet(args)
    import math  # noqa: PLC0415

    from backend.db import DatabaseError  # noqa: PLC0415
    from participation.dataset import build_dataset  # noqa: PLC0415
    from participation.evaluate import (  # noqa: PLC0415
        CVConfig,
        best_model,
        evaluate,
        make_models,
    )
    from participation.recommend import recommend  # noqa: PLC0415

    try:
        with _database(args) as (db, _):
            records = _load(db, [args.subject], args.synthetic)
    except DatabaseError as exc:
        return _fail(str(exc))
    data = build_dataset(records)
    config = CVConfig(repeats=3, seed=args.seed)
    if args.model is None:
        evaluation = evaluate(data, make_models(seed=args.seed), config, pooled=False)
        name = best_model(evaluation, subject=args.subject)
    else:
        evaluation = evaluate(data, make_models([args.model], seed=args.seed), config,
                              pooled=False)  # fmt: skip
        name = args.model
    mae = evaluation.row(name, args.subject).summary.metrics["mae"].value
    model = make_models([name], seed=args.seed)[0]
    # A mean absolute error e of a roughly normal error is an sd of e·√(π/2).
    result = recommend(
        data,
        model,
        mode=args.mode,
        target=args.target,
        model_error_sd=mae * math.sqrt(math.pi / 2.0),
        seed=args.seed,
    )
    if args.json:
        print(json.dumps(result.as_dict()))
        return 0
    p = result.params
    print(
        f"suggestion for {args.subject} ({args.mode}, target {result.target:g}): "
        f"k_l {p.k_l_mm_per_n_s:.2f} mm/(N·s), F_i {p.f_i_n:.1f} N, V_lm {p.v_lm_mm_s:.0f} mm/s"
    )
    print(
        f"predicted score {result.predicted_score:.2f} ± {result.score_sd:.2f} "
        f"(current parameters: {result.current_predicted_score:.2f}); model {result.model}, "
        f"cross-validated MAE {mae:.2f}, {result.n_sessions} sessions"
    )
    return 0
