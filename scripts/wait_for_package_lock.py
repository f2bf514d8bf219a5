"""Wait (bounded) until no other apt-get or dpkg holds Debian's package locks.

``scripts/setup --test`` runs this before it installs Chromium: on a shared machine another
apt-get often holds the dpkg lock for minutes, and apt-get would fail at once. apt and dpkg
take POSIX record locks (``fcntl``) on the lock files; this takes each one briefly in the
same way (never holding it) to see whether it is free. One line says why it waits.

Exit status: 0 when the locks are free (or cannot be inspected: not root, no such file; apt's
own ``DPkg::Lock::Timeout`` still applies then), 1 after ``--timeout`` seconds.
"""

from __future__ import annotations

import argparse
import errno
import fcntl
import os
import sys
import time
from collections.abc import Sequence

LOCKS = (
    "/var/lib/dpkg/lock-frontend",
    "/var/lib/dpkg/lock",
    "/var/lib/apt/lists/lock",
    "/var/cache/apt/archives/lock",
)


def held_lock(paths: Sequence[str]) -> str | None:
    """The first of ``paths`` another process holds locked, or None."""
    for path in paths:
        try:
            fd = os.open(path, os.O_RDWR)
        except OSError:
            continue  # absent or not ours to open: nothing to wait for here
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno in (errno.EACCES, errno.EAGAIN):
                return path
            raise
        else:
            fcntl.lockf(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)
    return None


def wait_for_locks(paths: Sequence[str], *, timeout_s: float, poll_s: float = 1.0) -> bool:
    """Wait until none of ``paths`` is held; False when ``timeout_s`` passed first."""
    deadline = time.monotonic() + timeout_s
    announced = False
    while (path := held_lock(paths)) is not None:
        if time.monotonic() >= deadline:
            print(
                f"setup: {path} is still held by another apt-get or dpkg after {timeout_s:.0f} s; "
                "run ./scripts/test again once it finished",
                file=sys.stderr,
            )
            return False
        if not announced:
            print(
                f"setup: waiting for another apt-get or dpkg to finish ({path}; "
                f"at most {timeout_s:.0f} s)",
                file=sys.stderr,
            )
            announced = True
        time.sleep(poll_s)
    return True


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timeout", type=float, default=300.0, help="seconds (default 300)")
    parser.add_argument("--lock", action="append", help="lock file to watch (default: apt's)")
    args = parser.parse_args(argv)
    return 0 if wait_for_locks(args.lock or LOCKS, timeout_s=args.timeout) else 1


if __name__ == "__main__":
    sys.exit(main())
