"""Telemetry: the robot's chunk upload, the bounded columnar read, and the verification report."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Base64Bytes, Field

from backend.schemas.common import RequestModel, ResponseModel
from backend.telemetry_store import MAX_CHUNK_SAMPLES, MAX_SEQ, MAX_TICK, Completeness

TickNumber = Annotated[int, Field(ge=0, le=MAX_TICK)]


class TelemetryChunkIn(RequestModel):
    """One chunk from the controller (``POST /robot/sessions/{id}/telemetry``).

    ``columns`` maps every name of ``controller.telemetry.TELEMETRY_COLUMNS`` to the base64 of
    its ``n_samples`` little-endian values of the column's dtype (``ndarray.tobytes()``).
    """

    seq: int = Field(ge=0, le=MAX_SEQ, description="chunk number in the session, from 0")
    first_tick: TickNumber = Field(description="tick of the first sample")
    n_samples: int = Field(ge=1, le=MAX_CHUNK_SAMPLES, description="samples in the chunk")
    columns: dict[str, Base64Bytes] = Field(
        description="column name → base64 of the column's little-endian bytes"
    )


class TelemetryIngestPublic(ResponseModel):
    """Outcome of an upload: ``stored`` (201) or ``duplicate`` (200, nothing stored)."""

    session_id: int
    seq: int
    status: Literal["stored", "duplicate"]
    checksum: str = Field(description="SHA-256 hex of the chunk's uncompressed column bytes")
    session_n_samples: int = Field(description="samples stored for the session afterwards")


class TelemetryWindowPublic(ResponseModel):
    """Columnar samples of a tick range, decimated to ``every``-th tick.

    Non-finite values (NaN, ±inf) are ``null``: JSON has no such numbers.
    """

    session_id: int
    from_tick: int | None
    to_tick: int | None
    every: int = Field(description="decimation applied: every k-th tick on the grid")
    n_samples: int
    columns: dict[str, list[float | int | None]]


class TickRange(ResponseModel):
    first_tick: int
    last_tick: int


class TelemetryVerificationPublic(ResponseModel):
    """Completeness and checksum of a session's stored telemetry.

    ``checksum`` is computed now from the stored chunks; ``stored_checksum`` is the one recorded
    when the controller's summary arrived (None before). ``deep`` says whether every chunk's
    payload was re-read and its checksum re-verified.
    """

    session_id: int
    complete: bool
    deep: bool
    n_chunks: int
    n_samples: int
    first_tick: int | None
    last_tick: int | None
    checksum: str | None
    stored_checksum: str | None
    checksum_matches: bool | None = Field(
        description="computed == stored checksum; None while nothing is stored"
    )
    telemetry_complete: bool | None = Field(
        description="the completeness recorded on the session at its summary (None before)"
    )
    n_gaps: int
    gaps: list[TickRange]
    n_overlaps: int
    overlaps: list[TickRange]
    missing_ticks: int
    missing_seqs: int
    corrupt_chunks: list[int]
    problems: list[str]

    @classmethod
    def build(
        cls,
        session_id: int,
        result: Completeness,
        *,
        stored_checksum: str | None,
        telemetry_complete: bool | None,
    ) -> TelemetryVerificationPublic:
        """The report for ``result`` and what the session row recorded."""
        matches = (
            None
            if stored_checksum is None or result.checksum is None
            else stored_checksum == result.checksum
        )
        return cls(
            session_id=session_id,
            complete=result.complete,
            deep=result.deep,
            n_chunks=result.n_chunks,
            n_samples=result.n_samples,
            first_tick=result.first_tick,
            last_tick=result.last_tick,
            checksum=result.checksum,
            stored_checksum=stored_checksum,
            checksum_matches=matches,
            telemetry_complete=telemetry_complete,
            n_gaps=result.n_gaps,
            gaps=[TickRange(first_tick=a, last_tick=b) for a, b in result.gaps],
            n_overlaps=result.n_overlaps,
            overlaps=[TickRange(first_tick=a, last_tick=b) for a, b in result.overlaps],
            missing_ticks=result.missing_ticks,
            missing_seqs=result.missing_seqs,
            corrupt_chunks=list(result.corrupt_chunks),
            problems=list(result.problems),
        )
