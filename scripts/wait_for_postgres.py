"""Exit 0 once the PostgreSQL server of a SQLAlchemy URL answers a query, 1 after the timeout."""

from __future__ import annotations

import argparse
import sys
import time

import psycopg


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("url", help="postgresql+psycopg://user@host:port/db")
    parser.add_argument("--timeout", type=float, default=2.0, help="seconds to keep trying")
    args = parser.parse_args()
    conninfo = args.url.replace("postgresql+psycopg://", "postgresql://", 1)
    deadline = time.monotonic() + args.timeout
    while True:
        try:
            with psycopg.connect(conninfo, connect_timeout=2) as conn:
                conn.execute("SELECT 1")
            return 0
        except psycopg.OperationalError as exc:
            if time.monotonic() >= deadline:
                print(f"PostgreSQL at {args.url} is unreachable: {exc}".strip(), file=sys.stderr)
                return 1
            time.sleep(0.5)


if __name__ == "__main__":
    sys.exit(main())
