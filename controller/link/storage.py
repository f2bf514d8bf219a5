"""Is there room to journal a session? The controller's refusal to start one without it.

A session starts only when the journal's directory is writable (a probe file is created,
written, fsync'd and removed: ``os.access`` does not see a read-only mount or a full disk) and
its file system has at least the reserve free: ``reserve_bytes`` of journal, the bytes one
sample takes on disk (``controller.link.journal.BYTES_PER_SAMPLE``) times the samples of
``reserve_s`` seconds at the session's period (default ten minutes, ``controller.defaults``).
Each answer is one line that names the directory, what is free and what is needed.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from controller.link.journal import BYTES_PER_SAMPLE

__all__ = ["check_room", "free_bytes", "reserve_bytes"]


def reserve_bytes(reserve_s: float, period_s: float) -> int:
    """Journal bytes that ``reserve_s`` seconds of telemetry at ``period_s`` take on disk."""
    if reserve_s <= 0.0:
        return 0
    return math.ceil(reserve_s / period_s) * BYTES_PER_SAMPLE


def free_bytes(directory: Path) -> int:
    """Bytes free for an unprivileged writer on the file system holding ``directory``."""
    stat = os.statvfs(directory)
    return stat.f_bavail * stat.f_frsize


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def check_room(directory: Path, need_bytes: int, reserve_s: float) -> str | None:
    """None if ``directory`` is writable with ``need_bytes`` free, else the reason (one line)."""
    probe = directory / ".helrr-write-probe"
    try:
        directory.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.write(fd, b"helrr")
            os.fsync(fd)
        finally:
            os.close(fd)
            probe.unlink(missing_ok=True)
        free = free_bytes(directory)
    except OSError as exc:
        return f"the data directory {directory} is not writable ({exc.strerror or exc})"
    if free < need_bytes:
        return (f"the data directory {directory} has {_mb(free)} free, less than the "
                f"{_mb(need_bytes)} reserve ({reserve_s:g} s of journal); free space or give "
                "--journal-reserve")  # fmt: skip
    return None
