"""A subject's progress page: the "trained" rule, the weekly figures drawn from the sessions that
trained only (a faulted 1 s / 0-cycle session is listed, marked, and pulls no figure), work
and power read once from the telemetry, the range reached against the controller's own angle
estimate, bad query bounds, and who may read it."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.models import Questionnaire, SessionDigest, Subject, TrainingSession
from backend.progress_rules import (
    MIN_TRAINED_ACTIVE_S,
    SessionFigures,
    angles_deg,
    combine,
    iso_week,
    trained_verdict,
)
from backend.telemetry_store import RawChunk, arrays_to_columns, ingest_chunk
from controller.leg import LegModel, estimate_angles
from controller.session import LegSpec
from tests.backend.conftest import UserClient
from tests.backend.test_mechanics import FORCE_N, SPEED_MM_S, circle_block
from tests.factories import make_session, make_subject

MONDAY = dt.datetime(2026, 11, 30, 9, 0, tzinfo=dt.UTC)  # ISO week 2026-W49
LEG = LegSpec(thigh_mm=430.0, calf_mm=400.0, hip_mm=(-1100.0, 700.0))


def summary(active_s: float, cycles: int, **extra: float) -> dict[str, float]:
    return {"final_state": "done", "reason": "done", "duration_s": active_s + 120.0,
            "wall_s": active_s + 120.0, "active_s": active_s, "cycles": cycles,
            "distance_mm": 1.0, "mean_speed_mm_s": 1.0, "rms_error_mm": 2.0, "mav_n": 10.0,
            "rms_n": 12.0, "var_n2": 144.0, "zc": 30, **extra}  # fmt: skip


def ended(db: Session, subject: Subject, when: dt.datetime, **values: object) -> TrainingSession:
    values.setdefault("status", "completed")
    return make_session(db, subject=subject, started_at=when, ended_at=when, **values)


# --- the rule ---------------------------------------------------------------------------------


def test_the_trained_rule_and_its_reasons() -> None:
    assert trained_verdict("completed", summary(600.0, 80)) == (True, None)
    assert trained_verdict("fault", summary(1.0, 0)) == (False, "faulted after 1 s with 0 cycles")
    assert trained_verdict("aborted", summary(0.0, 0)) == (
        False, "aborted before the active phase",
    )  # fmt: skip
    assert trained_verdict("completed", summary(MIN_TRAINED_ACTIVE_S - 1, 5))[0] is False
    assert trained_verdict("completed", summary(MIN_TRAINED_ACTIVE_S, 1)) == (True, None)
    assert trained_verdict("completed", summary(300.0, 0)) == (
        False, "ended after 300 s with 0 cycles",
    )  # fmt: skip
    assert trained_verdict("fault", None) == (False, "faulted without an end-of-session summary")
    # A controller that reported no active time: the wall time stands in (an upper bound).
    older = summary(600.0, 80)
    del older["active_s"]
    assert trained_verdict("completed", older) == (True, None)


def test_weeks_combine_work_over_time_and_cadence_over_active_minutes() -> None:
    def figures(active_s: float, cycles: int, work_j: float, mav: float) -> SessionFigures:
        return SessionFigures(
            active_s=active_s, cycles=cycles, work_j=work_j, mechanics_active_s=active_s,
            rms_error_mm=None, mav_n=mav, rms_n=None, var_n2=None, zc=None,
            hip_min_deg=10.0, hip_max_deg=60.0 + mav, knee_min_deg=None, knee_max_deg=None,
            score=None, borg_cr10=None, pain_nrs=None,
        )  # fmt: skip

    week = combine([figures(600.0, 80, 1200.0, 10.0), figures(300.0, 30, 900.0, 20.0)])
    assert week["sessions"] == 2
    assert week["active_min"] == pytest.approx(15.0)
    assert week["cycles"] == 110
    assert week["mean_power_w"] == pytest.approx(2100.0 / 900.0)
    assert week["cadence_rpm"] == pytest.approx(110 / 15.0)
    assert week["mav_n"] == pytest.approx(15.0)
    assert (week["hip_min_deg"], week["hip_max_deg"]) == (10.0, 80.0)
    assert week["rms_n"] is None and week["knee_max_deg"] is None
    assert combine([])["cadence_rpm"] is None


def test_iso_weeks_across_a_year_end() -> None:
    assert iso_week(dt.date(2026, 12, 31)) == ("2026-W53", dt.date(2026, 12, 28))
    assert iso_week(dt.date(2027, 1, 4)) == ("2027-W01", dt.date(2027, 1, 4))


def test_the_array_angles_are_the_control_loops_estimate() -> None:
    leg = LEG.model()
    rng = np.random.default_rng(3)
    y = rng.uniform(-1600.0, -500.0, 400)
    z = rng.uniform(0.0, 1400.0, 400)  # reachable and out of reach (clamped) alike
    hip, knee = angles_deg(y, z, leg)
    for i in range(len(y)):
        expected = estimate_angles(float(y[i]), float(z[i]), leg)
        assert (hip[i], knee[i]) == pytest.approx(expected, abs=1e-9)
    at_hip, _ = angles_deg([leg.hip_y_mm], [leg.hip_z_mm], LegModel(430.0, 400.0, -1100.0, 700.0))
    assert at_hip[0] == pytest.approx(estimate_angles(-1100.0, 700.0, leg)[0])


# --- the route --------------------------------------------------------------------------------


def store_circle(db: Session, row: TrainingSession, n_chunks: int = 4) -> None:
    """Telemetry of a pedal turning a circle; the summary is kept aside while it is stored (a
    summary seals the telemetry it accounts for, and this one accounts for none)."""
    kept, row.summary = row.summary, None
    db.commit()
    for seq, first in enumerate(range(0, 250 * n_chunks, 250)):
        chunk = RawChunk(seq=seq, first_tick=first, n_samples=250,
                         columns=arrays_to_columns(circle_block(first, 250, phase=1)))  # fmt: skip
        ingest_chunk(db=db, session=row, chunk=chunk)
    row.summary = kept
    db.commit()


def test_a_faulted_one_second_session_is_listed_and_pulls_no_figure(
    therapist_client: UserClient, db: Session
) -> None:
    subject = make_subject(db)
    first = ended(db, subject, MONDAY, summary=summary(600.0, 80, mav_n=10.0, rms_error_mm=2.0))
    second = ended(db, subject, MONDAY + dt.timedelta(days=2),
                   summary=summary(900.0, 90, mav_n=20.0, rms_error_mm=4.0))  # fmt: skip
    faulted = ended(db, subject, MONDAY + dt.timedelta(days=3), status="fault",
                    summary=summary(1.0, 0, mav_n=95.0, rms_error_mm=40.0, zc=0))  # fmt: skip
    next_week = ended(db, subject, MONDAY + dt.timedelta(days=7), summary=summary(1200.0, 100))
    make_session(db, subject=subject, status="running")  # not ended: not listed
    db.add(Questionnaire(session_id=first.id, feeling="excitement", score=3, borg_cr10=4.5,
                         pain_nrs=2, comment="free text stays out"))  # fmt: skip
    db.commit()

    answer = therapist_client.get(f"/api/v1/subjects/{subject.id}/progress")
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert [s["session_id"] for s in body["sessions"]] == [
        first.id, second.id, faulted.id, next_week.id,
    ]  # fmt: skip
    marked = body["sessions"][2]
    assert marked["trained"] is False
    assert marked["reason"] == "faulted after 1 s with 0 cycles"
    assert [s["trained"] for s in body["sessions"]] == [True, True, False, True]
    assert body["untrained_sessions"] == 1
    assert [w["week"] for w in body["weeks"]] == ["2026-W49", "2026-W50"]
    week = body["weeks"][0]
    assert week["week_start"] == "2026-11-30"
    assert week["untrained_sessions"] == 1
    figures = week["figures"]
    assert figures["sessions"] == 2
    assert figures["mav_n"] == pytest.approx(15.0)  # not (10 + 20 + 95) / 3
    assert figures["rms_error_mm"] == pytest.approx(3.0)
    assert figures["cadence_rpm"] == pytest.approx(170 / 25.0)
    assert figures["active_min"] == pytest.approx(25.0)
    assert figures["score"] == 3 and figures["borg_cr10"] == 4.5 and figures["pain_nrs"] == 2
    assert body["total"]["sessions"] == 3 and body["total"]["cycles"] == 270
    assert "free text" not in answer.text
    assert body["rule"] == {"min_active_s": 60.0, "min_cycles": 1}


def test_work_power_and_range_come_from_the_telemetry_once(
    therapist_client: UserClient, db: Session
) -> None:
    subject = make_subject(db)
    program = {"warmup_s": 0.0, "cooldown_s": 0.0, "leg": LEG.model_dump(mode="json")}
    row = ended(db, subject, MONDAY, summary=summary(120.0, 12), program=program)
    store_circle(db, row)
    url = f"/api/v1/subjects/{subject.id}/progress"
    body = therapist_client.get(url).json()
    figures = body["sessions"][0]["figures"]
    mechanics = therapist_client.get(f"/api/v1/sessions/{row.id}/mechanics").json()
    assert figures["work_j"] == pytest.approx(mechanics["work_j"], rel=1e-12)
    assert figures["mean_power_w"] == pytest.approx(abs(FORCE_N) * SPEED_MM_S / 1000, rel=1e-6)
    # The range reached, against the control loop's per-tick estimate over every sample.
    block = circle_block(0, 1000, phase=1)
    angles = [estimate_angles(y, z, LEG.model())
              for y, z in zip(block["pedal_y_mm"], block["pedal_z_mm"], strict=True)]  # fmt: skip
    hips, knees = zip(*angles, strict=True)
    assert figures["hip_min_deg"] == pytest.approx(min(hips), abs=1e-9)
    assert figures["hip_max_deg"] == pytest.approx(max(hips), abs=1e-9)
    assert figures["knee_min_deg"] == pytest.approx(min(knees), abs=1e-9)
    assert figures["knee_max_deg"] == pytest.approx(max(knees), abs=1e-9)

    # Stored once: a second read takes the stored digest (marked here to tell them apart) ...
    db.expire_all()
    digest = db.get(SessionDigest, row.id)
    assert digest is not None and digest.n_samples == 1000
    digest.work_j = 12345.0
    db.commit()
    assert therapist_client.get(url).json()["sessions"][0]["figures"]["work_j"] == 12345.0
    # ... until more telemetry arrived: then it is computed again.
    kept, row.summary = row.summary, None
    chunk = RawChunk(seq=4, first_tick=1000, n_samples=250,
                     columns=arrays_to_columns(circle_block(1000, 250, phase=1)))  # fmt: skip
    ingest_chunk(db=db, session=row, chunk=chunk)
    row.summary = kept
    db.commit()
    again = therapist_client.get(url).json()["sessions"][0]["figures"]
    assert again["work_j"] == pytest.approx(25.0 * 1249 * mechanics["work_j"] / (25.0 * 999))
    assert db.scalar(sa.select(sa.func.count()).select_from(SessionDigest)) == 1


def test_a_session_without_a_leg_model_reaches_no_range(
    therapist_client: UserClient, db: Session
) -> None:
    subject = make_subject(db)
    row = ended(db, subject, MONDAY, summary=summary(120.0, 12))
    store_circle(db, row, n_chunks=1)
    figures = therapist_client.get(f"/api/v1/subjects/{subject.id}/progress").json()["weeks"][0][
        "figures"
    ]
    assert figures["hip_min_deg"] is None and figures["knee_max_deg"] is None
    assert figures["work_j"] > 0


def test_the_range_of_dates(therapist_client: UserClient, db: Session) -> None:
    subject = make_subject(db)
    ended(db, subject, MONDAY, summary=summary(600.0, 80))
    ended(db, subject, MONDAY + dt.timedelta(days=7), summary=summary(600.0, 80))
    url = f"/api/v1/subjects/{subject.id}/progress"
    only_first = therapist_client.get(url, params={"from": "2026-11-30", "to": "2026-12-06"})
    assert [w["week"] for w in only_first.json()["weeks"]] == ["2026-W49"]
    later = therapist_client.get(url, params={"from": "2026-12-07T00:00"}).json()
    assert [w["week"] for w in later["weeks"]] == ["2026-W50"]


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"from": "last week"}, "from"),
        ({"to": "1700000000"}, "to"),
        ({"from": "2026-12-07", "to": "2026-12-01"}, "to"),
    ],
)
def test_bad_bounds_are_refused_naming_the_field(
    therapist_client: UserClient, db: Session, params: dict[str, str], field: str
) -> None:
    subject = make_subject(db)
    answer = therapist_client.get(f"/api/v1/subjects/{subject.id}/progress", params=params)
    assert answer.status_code == 422, answer.text
    assert field in answer.text


def test_who_may_read_it(
    user_client_factory: object, researcher_client: UserClient, db: Session, client: object
) -> None:
    outsider = user_client_factory("therapist")  # type: ignore[operator]
    subject = make_subject(db, care_team=[])
    ended(db, subject, MONDAY, summary=summary(600.0, 80))
    url = f"/api/v1/subjects/{subject.id}/progress"
    # As the subject's sessions: every signed-in role reads the pseudonymous figures.
    sessions = outsider.get("/api/v1/sessions", params={"subject_id": subject.id})
    assert sessions.status_code == 200
    assert outsider.get(url).status_code == 200
    assert researcher_client.get(url).status_code == 200
    assert client.get(url).status_code == 401  # type: ignore[attr-defined]
    assert outsider.get("/api/v1/subjects/999999/progress").status_code == 404
    audited = db.scalars(
        sa.text("SELECT action FROM audit_events WHERE action = 'subject.progress.read'")
    ).all()
    assert len(audited) == 2
