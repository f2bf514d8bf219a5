"""Telemetry ingest rate through the real ingest path, on SQLite and PostgreSQL.

Two figures per database, each on a fresh running session:
- **HTTP**: ``POST /api/v1/robot/sessions/{id}/telemetry`` with the robot's token, JSON with
  base64 columns, through the whole app (auth, validation, store, commit) in a TestClient;
- **store**: ``backend.telemetry_store.ingest_chunk`` alone (validate, checksum, compress,
  overlap check, insert, counters, commit).
Chunks are the controller's: 50 samples (100 ms at 500 Hz). One robot produces 500 samples/s;
the target is at least 20 robots' worth (10,000 samples/s) on SQLite. SQLite runs as the app
configures it (WAL, synchronous=FULL: every commit is flushed to disk).

    .venv/bin/python bench/bench_ingest.py [--chunks N] [--db sqlite|postgres|both]
"""

from __future__ import annotations

import argparse
import base64
import datetime as dt
import logging
import statistics
import time

from backend_bench_db import (
    add_database_arguments,
    add_people,
    add_robot,
    kinds,
    make_bench_app,
    new_session_row,
    reachable,
    session_factory,
    telemetry_arrays,
    temporary_database,
)
from fastapi.testclient import TestClient

from backend.telemetry_store import RawChunk, arrays_to_columns, ingest_chunk

SAMPLES_PER_CHUNK = 50
ROBOT_RATE_SAMPLES_S = 500.0


def _chunks(n_chunks: int) -> list[RawChunk]:
    return [
        RawChunk(seq, seq * SAMPLES_PER_CHUNK, SAMPLES_PER_CHUNK,
                 arrays_to_columns(telemetry_arrays(seq * SAMPLES_PER_CHUNK,
                                                    SAMPLES_PER_CHUNK)))
        for seq in range(n_chunks)
    ]  # fmt: skip


def _report(label: str, durations_s: list[float]) -> None:
    total_s = sum(durations_s)
    rate = len(durations_s) * SAMPLES_PER_CHUNK / total_s
    ordered = sorted(durations_s)
    p50 = statistics.median(ordered) * 1e3
    p99 = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))] * 1e3
    print(
        f"  {label:6s} {rate:10.0f} samples/s = {rate / ROBOT_RATE_SAMPLES_S:6.1f} robots"
        f"   per chunk p50 {p50:6.2f} ms  p99 {p99:6.2f} ms   ({len(durations_s)} chunks)"
    )


def bench(kind: str, postgres_url: str, n_chunks: int) -> None:
    if not reachable(kind, postgres_url):  # type: ignore[arg-type]
        return
    chunks = _chunks(n_chunks)
    bodies = [
        {"seq": c.seq, "first_tick": c.first_tick, "n_samples": c.n_samples,
         "columns": {k: base64.b64encode(v).decode("ascii") for k, v in c.columns.items()}}
        for c in chunks
    ]  # fmt: skip
    with temporary_database(kind, postgres_url) as (url, data_dir):  # type: ignore[arg-type]
        factory = session_factory(url)
        now = dt.datetime.now(dt.UTC)
        with factory() as db:
            therapist, (subject,) = add_people(db, n_subjects=1)
            robot, token = add_robot(db)
            http_row = new_session_row(subject, therapist, robot, status="running", started=now)
            store_row = new_session_row(subject, therapist, robot, status="running", started=now)
            db.add_all([http_row, store_row])
            db.commit()
            http_id = http_row.id
        app = make_bench_app(url, data_dir)
        print(f"{kind}:")
        with TestClient(app, headers={"Authorization": f"Bearer {token}"}) as client:
            path = f"/api/v1/robot/sessions/{http_id}/telemetry"
            durations: list[float] = []
            for body in bodies:
                start = time.perf_counter()
                response = client.post(path, json=body)
                durations.append(time.perf_counter() - start)
                if response.status_code != 201:
                    raise SystemExit(f"ingest failed: {response.status_code} {response.text}")
            _report("HTTP", durations)
        with factory() as db:
            row = db.get(type(store_row), store_row.id)
            assert row is not None
            durations = []
            for chunk in chunks:
                start = time.perf_counter()
                ingest_chunk(db=db, session=row, chunk=chunk)
                durations.append(time.perf_counter() - start)
            _report("store", durations)
        factory.kw["bind"].dispose()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--chunks", type=int, default=1000, help="chunks per figure (50 samples)")
    add_database_arguments(parser)
    args = parser.parse_args()
    # The robot-link hub warns about robots without a link; that is not this benchmark's topic.
    logging.getLogger("backend.link").setLevel(logging.ERROR)
    for kind in kinds(args):
        bench(kind, args.postgres_url, args.chunks)


if __name__ == "__main__":
    main()
