"""Latency of the session list (``GET /api/v1/sessions``) with 10,000 sessions stored.

Sessions are spread over 500 subjects, four statuses, both modes and a year of start dates.
Each query runs ``--requests`` times through the app (TestClient, personal API token, the
audit event every list read writes included); p50, p99 and max are printed per query:
the first page, a subject's sessions, a status with a date range, a deep page (offset 9,000).

    .venv/bin/python bench/bench_session_list.py [--sessions N] [--requests N] [--db ...]
"""

from __future__ import annotations

import argparse
import datetime as dt
import logging
import statistics
import time

from backend_bench_db import (
    add_api_token,
    add_database_arguments,
    add_people,
    kinds,
    make_bench_app,
    new_session_row,
    reachable,
    session_factory,
    temporary_database,
)
from fastapi.testclient import TestClient

STATUSES = ("completed", "completed", "aborted", "planned")


def _fill(factory: object, n_sessions: int) -> tuple[str, int]:
    """Store the sessions; returns an API token and the id of a subject with sessions."""
    start = dt.datetime(2024, 1, 1, tzinfo=dt.UTC)
    with factory() as db:  # type: ignore[operator]
        therapist, subjects = add_people(db, n_subjects=500)
        token = add_api_token(db, therapist)
        rows = []
        for i in range(n_sessions):
            row = new_session_row(
                subjects[i % len(subjects)], therapist, None,
                status=STATUSES[i % len(STATUSES)],
                started=start + dt.timedelta(minutes=53 * i),
            )  # fmt: skip
            if i % 3 == 0:
                row.mode, row.direction = "cpm", None
            rows.append(row)
        db.add_all(rows)
        db.commit()
        return token, subjects[7].id


def _percentiles(durations_s: list[float]) -> str:
    ordered = sorted(durations_s)
    p99 = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]
    return (f"p50 {statistics.median(ordered) * 1e3:6.2f} ms  p99 {p99 * 1e3:6.2f} ms  "
            f"max {ordered[-1] * 1e3:6.2f} ms")  # fmt: skip


def bench(kind: str, postgres_url: str, n_sessions: int, n_requests: int) -> None:
    if not reachable(kind, postgres_url):  # type: ignore[arg-type]
        return
    with temporary_database(kind, postgres_url) as (url, data_dir):  # type: ignore[arg-type]
        factory = session_factory(url)
        token, subject_id = _fill(factory, n_sessions)
        factory.kw["bind"].dispose()
        app = make_bench_app(url, data_dir)
        queries = {
            "first page": {},
            "one subject": {"subject_id": subject_id},
            "status+dates": {"status": "completed", "from": "2024-03-01", "to": "2024-03-31"},
            "offset 9000": {"offset": 9000, "limit": 50},
        }
        print(f"{kind}: {n_sessions} sessions, {n_requests} requests per query")
        with TestClient(app, headers={"Authorization": f"Bearer {token}"}) as client:
            for label, params in queries.items():
                client.get("/api/v1/sessions", params=params)  # warm the caches
                durations: list[float] = []
                count = 0
                for _ in range(n_requests):
                    begin = time.perf_counter()
                    response = client.get("/api/v1/sessions", params=params)
                    durations.append(time.perf_counter() - begin)
                    if response.status_code != 200:
                        raise SystemExit(f"{label}: {response.status_code} {response.text}")
                    count = response.json()["count"]
                print(f"  {label:13s} {_percentiles(durations)}   (count {count})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sessions", type=int, default=10_000)
    parser.add_argument("--requests", type=int, default=300)
    add_database_arguments(parser)
    args = parser.parse_args()
    logging.getLogger("backend.link").setLevel(logging.ERROR)
    for kind in kinds(args):
        bench(kind, args.postgres_url, args.sessions, args.requests)


if __name__ == "__main__":
    main()
