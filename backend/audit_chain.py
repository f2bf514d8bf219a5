"""The audit log's hash chain: pure functions, no I/O.

Each audit row stores ``prev_hash`` (the ``row_hash`` of the row before it, or
:data:`GENESIS_HASH` for the first) and its own ``row_hash`` = SHA-256 over a canonical JSON of
its fields and ``prev_hash``. Changing, inserting or deleting any row in the middle breaks the
chain at that row; deleting rows at the end is caught by the chain head (the newest id and hash,
kept in ``audit_chain_head``). The canonical form fixes everything that could vary between
databases: the timestamp as UTC ISO 8601 with microseconds, JSON with sorted keys and no
whitespace, ids as integers.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Final

GENESIS_HASH: Final = "0" * 64


@dataclass(frozen=True, slots=True)
class ChainRow:
    """The hashed fields of one audit row."""

    id: int
    at: dt.datetime
    actor_id: int | None
    actor: str
    action: str
    object_type: str
    object_id: str | None
    subject_id: int | None
    outcome: str
    detail: dict[str, Any] | None
    prev_hash: str
    row_hash: str = ""


def canonical_time(at: dt.datetime) -> str:
    """``at`` as UTC ISO 8601 with microseconds; a naive value is taken as UTC (SQLite)."""
    if at.tzinfo is None:
        at = at.replace(tzinfo=dt.UTC)
    return at.astimezone(dt.UTC).isoformat(timespec="microseconds")


def row_hash(row: ChainRow) -> str:
    """The SHA-256 (hex) of the row's canonical form, ``prev_hash`` included."""
    document = {
        "id": row.id,
        "at": canonical_time(row.at),
        "actor_id": row.actor_id,
        "actor": row.actor,
        "action": row.action,
        "object_type": row.object_type,
        "object_id": row.object_id,
        "subject_id": row.subject_id,
        "outcome": row.outcome,
        "detail": row.detail,
        "prev_hash": row.prev_hash,
    }
    text = json.dumps(document, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


@dataclass(frozen=True, slots=True)
class ChainResult:
    """The outcome of :func:`verify_chain`: ``broken_id`` None means intact."""

    n_rows: int
    last_id: int | None
    broken_id: int | None = None
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.broken_id is None and not self.reason

    @property
    def message(self) -> str:
        """One line: intact with the count, or the first broken row and why."""
        if self.ok:
            return f"audit log intact: {self.n_rows} events, hash chain verified"
        return f"audit log broken at event {self.broken_id}: {self.reason}"


def verify_chain(
    rows: Iterable[ChainRow], *, head_id: int | None, head_hash: str | None, head_count: int | None
) -> ChainResult:
    """Check rows (in id order) link up, each hash matches its content, and the last row is
    the head's.

    Args:
        rows: every audit row, ascending id.
        head_id, head_hash, head_count: the chain head (None for all three when it is missing).
    Returns:
        The number of rows checked and the first broken row's id with the reason, if any.
    """
    expected_prev = GENESIS_HASH
    n_rows = 0
    last_id: int | None = None
    for row in rows:
        n_rows += 1
        if row.prev_hash != expected_prev:
            reason = "its prev_hash is not the hash of the row before it (a row was removed, "
            reason += "inserted or changed before it)"
            return ChainResult(n_rows, row.id, row.id, reason)
        if row_hash(row) != row.row_hash:
            return ChainResult(n_rows, row.id, row.id, "its content does not match its hash")
        expected_prev = row.row_hash
        last_id = row.id
    if n_rows and head_hash is None:
        return ChainResult(n_rows, last_id, last_id, "the chain head is missing")
    if head_hash is not None and (head_id != last_id or head_hash != expected_prev):
        where = head_id if head_id is not None else last_id
        return ChainResult(
            n_rows, last_id, where,
            f"the chain head names event {head_id}, the last row is {last_id}: rows after "
            f"{last_id} were removed, or the head was changed",
        )  # fmt: skip
    if head_count is not None and head_count != n_rows:
        return ChainResult(
            n_rows, last_id, last_id,
            f"the chain head counts {head_count} events, the table holds {n_rows}",
        )  # fmt: skip
    return ChainResult(n_rows, last_id)
