"""A subject's progress page: the one-time digest of a session's telemetry (work, power, range
reached), and the page's service once the digests are stored.

Prints, per database: the seconds to digest one session of ``--samples`` samples (read from
the store chunk by chunk, as ``GET /subjects/{id}/progress`` does the first time), and the
seconds of ``backend.progress.subject_progress`` for ``--sessions`` ended sessions whose
digests are stored (every later visit). The machine's load matters: say it with the figures.
"""

from __future__ import annotations

import argparse
import datetime as dt
import logging
import time

from backend_bench_db import (
    Kind,
    add_database_arguments,
    add_people,
    kinds,
    new_session_row,
    reachable,
    session_factory,
    telemetry_arrays,
    temporary_database,
)

from backend.progress import compute_digest, subject_progress
from backend.telemetry_store import RawChunk, arrays_to_columns, ingest_chunk
from controller.session import LegSpec

SAMPLES_PER_CHUNK = 500
LEG = LegSpec(thigh_mm=430.0, calf_mm=400.0, hip_mm=(-1100.0, 700.0))
SUMMARY = {"duration_s": 720.0, "wall_s": 720.0, "active_s": 600.0, "cycles": 80,
           "rms_error_mm": 2.0, "mav_n": 30.0, "rms_n": 33.0, "var_n2": 1100.0,
           "zc": 40}  # fmt: skip


def bench(kind: Kind, postgres_url: str, samples: int, sessions: int) -> None:
    if not reachable(kind, postgres_url):
        return
    with temporary_database(kind, postgres_url) as (url, _data_dir):
        factory = session_factory(url)
        with factory() as db:
            therapist, (subject,) = add_people(db, n_subjects=1)
            start = dt.datetime(2026, 9, 1, 9, tzinfo=dt.UTC)
            rows = []
            for i in range(sessions):
                row = new_session_row(subject, therapist, None, status="completed",
                                      started=start + dt.timedelta(days=2 * i))  # fmt: skip
                row.program = {**row.program, "leg": LEG.model_dump(mode="json")}
                db.add(row)
                rows.append(row)
            db.commit()
            big = rows[0]
            for seq, first in enumerate(range(0, samples, SAMPLES_PER_CHUNK)):
                n = min(SAMPLES_PER_CHUNK, samples - first)
                chunk = RawChunk(seq=seq, first_tick=first, n_samples=n,
                                 columns=arrays_to_columns(telemetry_arrays(first, n)))  # fmt: skip
                ingest_chunk(db=db, session=big, chunk=chunk)
            for row in rows:
                row.summary = dict(SUMMARY)
            db.commit()
            t0 = time.perf_counter()
            digest = compute_digest(db, big)
            once_s = time.perf_counter() - t0
            subject_progress(db, subject, start=None, stop=None)  # stores every digest
            t0 = time.perf_counter()
            answer = subject_progress(db, subject, start=None, stop=None)
            stored_s = time.perf_counter() - t0
        print(f"{kind}: digest of one {digest.n_samples}-sample session {once_s:.2f} s; "
              f"progress of {len(answer.sessions)} sessions in {len(answer.weeks)} weeks with "
              f"the digests stored {stored_s * 1000:.0f} ms")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--samples", type=int, default=300_000, help="samples of one session")
    parser.add_argument("--sessions", type=int, default=60, help="ended sessions of the subject")
    add_database_arguments(parser)
    args = parser.parse_args()
    logging.getLogger("backend.link").setLevel(logging.ERROR)
    for kind in kinds(args):
        bench(kind, args.postgres_url, args.samples, args.sessions)


if __name__ == "__main__":
    main()
