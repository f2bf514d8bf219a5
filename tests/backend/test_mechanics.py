"""The patient's mechanical work and mean power over the active phase (force × pedal speed),
from the stored telemetry: against the analytical figures of a pedal turning a circle at a
constant speed under a constant force, across chunk boundaries, gaps and other phases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sqlalchemy.orm import Session

from backend.session_summary import MechanicsTally
from backend.telemetry_store import RawChunk, arrays_to_columns, ingest_chunk
from tests.backend.conftest import UserClient
from tests.backend.telemetry_data import sample_arrays
from tests.factories import make_session

PERIOD_S = 0.002
RADIUS_MM = 100.0
SPEED_MM_S = 80.0
FORCE_N = -25.0  # a pull: work counts the magnitude


def circle_block(first_tick: int, n: int, phase: int) -> dict[str, np.ndarray]:
    arrays = sample_arrays(first_tick, n)
    ticks = np.arange(first_tick, first_tick + n, dtype=np.int64)
    angle = ticks * PERIOD_S * SPEED_MM_S / RADIUS_MM
    arrays["t_s"] = ticks * PERIOD_S
    arrays["pedal_x_mm"] = np.zeros(n)
    arrays["pedal_y_mm"] = -670.0 + RADIUS_MM * np.cos(angle)
    arrays["pedal_z_mm"] = 470.0 + RADIUS_MM * np.sin(angle)
    arrays["mcf_filtered_n"] = np.full(n, FORCE_N)
    arrays["phase"] = np.full(n, phase, dtype=arrays["phase"].dtype)
    return arrays


def chord_per_tick_mm() -> float:
    return 2 * RADIUS_MM * math.sin(PERIOD_S * SPEED_MM_S / RADIUS_MM / 2)


def test_constant_force_and_speed_give_force_times_distance() -> None:
    tally = MechanicsTally()
    tally.add(circle_block(0, 500, phase=0))  # warm-up: no work counted
    tally.add(circle_block(500, 700, phase=1))
    tally.add(circle_block(1200, 800, phase=1))  # a chunk boundary inside the active phase
    tally.add(circle_block(2000, 300, phase=2))  # cool-down
    steps = 1499  # ticks 500..1999: consecutive active pairs
    result = tally.result()
    assert result["work_j"] == pytest.approx(
        abs(FORCE_N) * steps * chord_per_tick_mm() / 1000, rel=1e-12
    )
    assert result["active_s"] == pytest.approx(steps * PERIOD_S, rel=1e-9)
    # P = |F|·|v|: the chord speed, a hair under the arc speed at this step.
    assert result["mean_power_w"] == pytest.approx(abs(FORCE_N) * SPEED_MM_S / 1000, rel=1e-6)


def test_a_gap_adds_no_step_and_no_active_time_gives_no_power() -> None:
    tally = MechanicsTally()
    tally.add(circle_block(0, 100, phase=1))
    tally.add(circle_block(150, 100, phase=1))  # ticks 100..149 missing
    result = tally.result()
    assert result["work_j"] == pytest.approx(25.0 * 198 * chord_per_tick_mm() / 1000, rel=1e-12)
    idle = MechanicsTally()
    idle.add(circle_block(0, 100, phase=0))
    assert idle.result() == {"work_j": 0.0, "mean_power_w": None, "active_s": 0.0}


def test_the_route_reads_every_stored_sample(therapist_client: UserClient, db: Session) -> None:
    row = make_session(db, therapist=therapist_client.user, status="completed")
    for seq, first in enumerate(range(0, 1000, 250)):
        chunk = RawChunk(seq=seq, first_tick=first, n_samples=250,
                         columns=arrays_to_columns(circle_block(first, 250, phase=1)))  # fmt: skip
        ingest_chunk(db=db, session=row, chunk=chunk)
    answer = therapist_client.get(f"/api/v1/sessions/{row.id}/mechanics")
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["n_samples"] == 1000
    assert body["work_j"] == pytest.approx(25.0 * 999 * chord_per_tick_mm() / 1000, rel=1e-9)
    assert body["mean_power_w"] == pytest.approx(25.0 * SPEED_MM_S / 1000, rel=1e-6)
    assert therapist_client.get("/api/v1/sessions/999999/mechanics").status_code == 404
