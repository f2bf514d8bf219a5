"""Test support: telemetry chunks shaped exactly as the controller's chunk builder emits them."""

from __future__ import annotations

import base64
from typing import Any

import numpy as np

from backend.telemetry_store import COLUMN_DTYPES, RawChunk, arrays_to_columns


def sample_arrays(first_tick: int, n_samples: int, *, seed: int = 0) -> dict[str, np.ndarray]:
    """Plausible column values for ticks first_tick..first_tick+n-1 (pseudo-random, seeded)."""
    rng = np.random.default_rng(seed + first_tick)
    ticks = np.arange(first_tick, first_tick + n_samples, dtype=np.int64)
    arrays: dict[str, np.ndarray] = {}
    for name, dtype in COLUMN_DTYPES.items():
        if name == "tick":
            arrays[name] = ticks
        elif name == "t_s":
            arrays[name] = ticks * 0.002
        elif dtype.kind == "f":
            arrays[name] = rng.normal(0.0, 100.0, n_samples)
        else:
            info = np.iinfo(dtype)
            arrays[name] = rng.integers(0, min(info.max, 200), n_samples, dtype=dtype)
    return arrays


def make_chunk(seq: int, first_tick: int, n_samples: int = 50, *, seed: int = 0) -> RawChunk:
    """A valid chunk of n_samples consecutive ticks."""
    return RawChunk(
        seq=seq,
        first_tick=first_tick,
        n_samples=n_samples,
        columns=arrays_to_columns(sample_arrays(first_tick, n_samples, seed=seed)),
    )


def chunk_body(chunk: RawChunk) -> dict[str, Any]:
    """The JSON body of the robot ingest route for a chunk (columns base64-encoded)."""
    return {
        "seq": chunk.seq,
        "first_tick": chunk.first_tick,
        "n_samples": chunk.n_samples,
        "columns": {
            name: base64.b64encode(data).decode("ascii") for name, data in chunk.columns.items()
        },
    }
