"""Parquet export of a 10-minute 500 Hz session: 300,000 samples, 6,000 stored chunks.

Prints, per database, the time ``iter_parquet`` takes to write the whole file (the generator
the route and ``helrr export parquet`` stream), the file's size and row groups, the peak of
Python allocations while writing (tracemalloc: bounded by a row group, not the session), and
the time pyarrow takes to read it back.

    .venv/bin/python bench/bench_parquet.py [--samples N] [--db sqlite|postgres|both]
"""

from __future__ import annotations

import argparse
import io
import logging
import os
import time
import tracemalloc

import pyarrow.parquet as pq
from backend_bench_db import (
    add_database_arguments,
    kinds,
    reachable,
    session_factory,
    temporary_database,
)
from bench_export import _fill

from backend.models import Subject, TrainingSession
from backend.parquet_export import iter_parquet, session_metadata


def bench(kind: str, postgres_url: str, n_samples: int, repeats: int) -> None:
    if not reachable(kind, postgres_url):  # type: ignore[arg-type]
        return
    with temporary_database(kind, postgres_url) as (url, _data_dir):  # type: ignore[arg-type]
        factory = session_factory(url)
        session_id, _, _ = _fill(factory, n_samples)
        with factory() as db:
            row = db.get(TrainingSession, session_id)
            assert row is not None
            subject = db.get(Subject, row.subject_id)
            assert subject is not None
            metadata = session_metadata(row=row, subject=subject, robot=None)
            times = []
            for _ in range(repeats):
                start = time.perf_counter()
                data = b"".join(iter_parquet(db=db, session_id=session_id, metadata=metadata))
                times.append(time.perf_counter() - start)
            tracemalloc.start()
            for _piece in iter_parquet(db=db, session_id=session_id, metadata=metadata):
                pass
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
        start = time.perf_counter()
        table = pq.read_table(io.BytesIO(data))
        read_s = time.perf_counter() - start
        groups = pq.ParquetFile(io.BytesIO(data)).metadata.num_row_groups
        assert table.num_rows == n_samples
        times.sort()
        print(f"{kind}: {n_samples} samples, write min {times[0]:.2f} s / median "
              f"{times[len(times) // 2]:.2f} s / max {times[-1]:.2f} s over {repeats} runs "
              f"({n_samples / times[len(times) // 2]:,.0f} rows/s); {len(data) / 2**20:.1f} MiB, "
              f"{groups} row groups; tracemalloc peak {peak / 2**20:.1f} MiB; "
              f"read back in {read_s:.2f} s")  # fmt: skip
        factory.kw["bind"].dispose()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=300_000)
    parser.add_argument("--repeats", type=int, default=3)
    add_database_arguments(parser)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    for kind in kinds(args):
        bench(kind, args.postgres_url, args.samples, args.repeats)


if __name__ == "__main__":
    main()
