"""Shared set-up of the backend benchmarks: a throwaway migrated database and an app on it.

SQLite: a file in a temporary directory. PostgreSQL: a schema of its own
(``helrr_bench_<pid>_<hex>``) in the database named by ``--postgres-url`` (default: the
``HELRR_TEST_POSTGRES_URL`` environment variable), dropped at the end. A PostgreSQL server that
does not answer is reported and skipped, never waited for.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import os
import secrets
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
import sqlalchemy as sa
from fastapi import FastAPI
from pydantic import SecretStr
from sqlalchemy.orm import Session

from backend.app import create_app
from backend.db import make_engine, make_session_factory, upgrade_database
from backend.models import ApiToken, Robot, Subject, TrainingSession, User
from backend.security import hash_token, new_token, token_display_prefix
from backend.settings import Settings

Kind = Literal["sqlite", "postgres"]


def add_database_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--db", choices=["sqlite", "postgres", "both"], default="both",
        help="which database(s) to measure (default both; PostgreSQL only if reachable)",
    )  # fmt: skip
    parser.add_argument(
        "--postgres-url",
        default=os.environ.get("HELRR_TEST_POSTGRES_URL", ""),
        help="postgresql+psycopg://user@host/db (default $HELRR_TEST_POSTGRES_URL)",
    )


def kinds(args: argparse.Namespace) -> list[Kind]:
    wanted: list[Kind] = ["sqlite", "postgres"] if args.db == "both" else [args.db]
    if "postgres" in wanted and not args.postgres_url:
        print("PostgreSQL: no --postgres-url and no HELRR_TEST_POSTGRES_URL; skipped")
        wanted.remove("postgres")
    return wanted


@contextlib.contextmanager
def temporary_database(kind: Kind, postgres_url: str) -> Iterator[tuple[str, Path]]:
    """A migrated empty database; yields its URL and a temporary data directory."""
    with tempfile.TemporaryDirectory(prefix="helrr-bench-") as tmp:
        data_dir = Path(tmp)
        if kind == "sqlite":
            url = f"sqlite:///{data_dir / 'helrr.db'}"
            upgrade_database(url)
            yield url, data_dir
            return
        schema = f"helrr_bench_{os.getpid()}_{secrets.token_hex(4)}"
        admin = make_engine(postgres_url, poolclass=sa.pool.NullPool)
        with admin.begin() as connection:
            connection.execute(sa.text(f'CREATE SCHEMA "{schema}"'))
        try:
            url = (
                sa.make_url(postgres_url)
                .update_query_dict({"options": f"-csearch_path={schema}"})
                .render_as_string(hide_password=False)
            )
            upgrade_database(url)
            yield url, data_dir
        finally:
            with admin.begin() as connection:
                connection.execute(sa.text(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE'))
            admin.dispose()


def reachable(kind: Kind, postgres_url: str) -> bool:
    if kind == "sqlite":
        return True
    try:
        engine = make_engine(postgres_url, poolclass=sa.pool.NullPool,
                             connect_args={"connect_timeout": 3})  # fmt: skip
        with engine.connect() as connection:
            connection.execute(sa.text("SELECT 1"))
        engine.dispose()
    except sa.exc.OperationalError as exc:
        print(f"PostgreSQL at {postgres_url} does not answer ({exc.orig}); skipped")
        return False
    return True


def make_bench_app(url: str, data_dir: Path) -> FastAPI:
    settings = Settings(
        database_url=url,
        data_dir=data_dir,
        secret_key=SecretStr(secrets.token_urlsafe(32)),
        environment="development",
        argon2_time_cost=1,
        argon2_memory_kib=8,
        argon2_parallelism=1,
        max_body_bytes=4 * 1024 * 1024,
        # Robots here upload over REST, with no link: the hub must not abort their sessions.
        link_grace_s=24 * 3600.0,
    )
    return create_app(settings)


def session_factory(url: str) -> Any:
    return make_session_factory(make_engine(url))


def add_people(db: Session, *, n_subjects: int) -> tuple[User, list[Subject]]:
    therapist = User(username="bench-therapist", display_name="Bench", password_hash="x",
                     role="therapist")  # fmt: skip
    db.add(therapist)
    subjects = [Subject(code=f"B-{i:05d}", affected_side="left") for i in range(n_subjects)]
    db.add_all(subjects)
    db.commit()
    return therapist, subjects


def add_robot(db: Session) -> tuple[Robot, str]:
    token = new_token("robot")
    robot = Robot(name=f"bench-{secrets.token_hex(3)}", token_hash=hash_token(token),
                  token_prefix=token_display_prefix(token))  # fmt: skip
    db.add(robot)
    db.commit()
    return robot, token


def add_api_token(db: Session, user: User) -> str:
    token = new_token("personal")
    db.add(ApiToken(user_id=user.id, name="bench", token_hash=hash_token(token),
                    prefix=token_display_prefix(token)))  # fmt: skip
    db.commit()
    return token


def new_session_row(
    subject: Subject, therapist: User, robot: Robot | None, *, status: str, started: dt.datetime
) -> TrainingSession:
    """A session row as the planning route stores one (default MOTomed circle, 10 minutes)."""
    params = {"f_i_n": 10.0, "k_l_mm_per_n_s": 7.5, "v_lm_mm_s": 70.0, "k_n_per_s": 1.0,
              "v_max_mm_s": 150.0}  # fmt: skip
    return TrainingSession(
        subject_id=subject.id,
        therapist_id=therapist.id,
        robot_id=None if robot is None else robot.id,
        mode="motomed",
        trajectory={"kind": "circle", "center_mm": [0.0, -670.0, 470.0], "radius_mm": 100.0},
        direction="ccw",
        program={
            "warmup_s": 0.0,
            "cooldown_s": 0.0,
            "passive_speed_mm_s": 50.0,
            "period_s": 0.002,
        },
        params_at_start=dict(params),
        params_current=dict(params),
        duration_target_s=600.0,
        status=status,
        created_at=started,
        started_at=None if status == "planned" else started,
    )


def telemetry_arrays(first_tick: int, n_samples: int, *, period_s: float = 0.002) -> dict[str, Any]:
    """Plausible samples of a pedal going round the reference circle at 8 cycles/min, with
    sensor noise: full-precision doubles, as the controller records them."""
    rng = np.random.default_rng(first_tick)
    ticks = np.arange(first_tick, first_tick + n_samples, dtype=np.int64)
    t_s = ticks * period_s
    angle = 2.0 * np.pi * t_s * 8.0 / 60.0
    noise = rng.normal(0.0, 0.05, (9, n_samples))
    force = 30.0 + 15.0 * np.sin(angle) + rng.normal(0.0, 2.0, n_samples)
    return {
        "tick": ticks,
        "t_s": t_s,
        "state": np.full(n_samples, 3, dtype=np.uint8),
        "phase": np.ones(n_samples, dtype=np.uint8),
        "flags": np.zeros(n_samples, dtype=np.uint32),
        "pedal_x_mm": noise[0],
        "pedal_y_mm": -670.0 + 100.0 * np.cos(angle) + noise[1],
        "pedal_z_mm": 470.0 + 100.0 * np.sin(angle) + noise[2],
        "len1_mm": 470.0 + 40.0 * np.sin(angle + 0.3) + noise[3],
        "len2_mm": 431.4 + noise[4],
        "len3_mm": 480.0 + 35.0 * np.cos(angle) + noise[5],
        "cmd1_mm_s": 30.0 * np.cos(angle + 0.3) + noise[6],
        "cmd2_mm_s": noise[7],
        "cmd3_mm_s": -25.0 * np.sin(angle) + noise[8],
        "vel1_mm_s": 30.0 * np.cos(angle + 0.25) + noise[6] * 2,
        "vel2_mm_s": noise[7] * 2,
        "vel3_mm_s": -25.0 * np.sin(angle - 0.05) + noise[8] * 2,
        "v_n_mm_s": np.abs(noise[0]) * 3,
        "v_t_mm_s": 80.0 + noise[1] * 10,
        "mcf_raw_n": force,
        "mcf_filtered_n": 30.0 + 15.0 * np.sin(angle - 0.05),
        "error_mm": noise[2] * 4,
        "path_phase": (angle / (2.0 * np.pi)) % 1.0,
        "cycles": (t_s * 8.0 / 60.0).astype(np.int32),
    }
