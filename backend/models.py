"""All database tables of the backend, as SQLAlchemy 2 typed ORM classes.

One module, portable across SQLite and PostgreSQL: JSON columns are ``sa.JSON``, binary data
``LargeBinary``, tick numbers ``BigInteger``, every timestamp a timezone-aware UTC
:class:`UTCDateTime`, and every closed vocabulary a non-native ``Enum`` (a VARCHAR with a CHECK
constraint), so that adding a value later is a migration of a constraint, not of a type.

Deletion rules, chosen for clinical records:
- A subject's sessions are never deleted with it (``RESTRICT``); erasure pseudonymises the
  subject row instead (see ``backend.api.routes.subjects``). Its identity row cascades.
- A session's parameter changes, safety events, telemetry chunks and questionnaire cascade
  with the session.
- Deleting a robot keeps its sessions (``robot_id`` becomes NULL); a user with sessions cannot
  be deleted (``RESTRICT``), only deactivated; answers lose the link to a deleted user
  (``SET NULL``); audit events keep the user's id and name as plain values (the audit table is
  append-only); care-team memberships cascade with the subject and with the user.
- A subject's program templates cascade with it; a template keeps going when its author is
  deleted (``created_by_id`` becomes NULL).
- Participation model versions cascade with their subject, their predictions with the model
  version and with the session.
"""

from __future__ import annotations

import datetime as dt
from typing import Any, Final, Literal, get_args

import sqlalchemy as sa
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.types import TypeDecorator

Role = Literal["admin", "therapist", "researcher"]
Sex = Literal["female", "male", "other", "unknown"]
AffectedSide = Literal["left", "right", "both", "none"]
SessionMode = Literal["motomed", "cpm"]
SessionDirection = Literal["ccw", "cw"]
SessionStatus = Literal["planned", "running", "paused", "completed", "aborted", "fault"]
ParameterSource = Literal["web", "viser", "api", "controller"]
Feeling = Literal["boredom", "relaxation", "excitement", "stress", "frustration"]
AuditOutcome = Literal["ok", "denied", "error"]
ParticipationScope = Literal["subject", "pooled"]
ParticipationStatus = Literal["training", "ready", "failed"]
SpasmResponse = Literal["hold", "release", "reverse"]

ROLES: Final[tuple[Role, ...]] = get_args(Role)
SEXES: Final[tuple[Sex, ...]] = get_args(Sex)
AFFECTED_SIDES: Final[tuple[AffectedSide, ...]] = get_args(AffectedSide)
SESSION_MODES: Final[tuple[SessionMode, ...]] = get_args(SessionMode)
SESSION_DIRECTIONS: Final[tuple[SessionDirection, ...]] = get_args(SessionDirection)
SESSION_STATUSES: Final[tuple[SessionStatus, ...]] = get_args(SessionStatus)
PARAMETER_SOURCES: Final[tuple[ParameterSource, ...]] = get_args(ParameterSource)
FEELINGS: Final[tuple[Feeling, ...]] = get_args(Feeling)
AUDIT_OUTCOMES: Final[tuple[AuditOutcome, ...]] = get_args(AuditOutcome)
PARTICIPATION_SCOPES: Final[tuple[ParticipationScope, ...]] = get_args(ParticipationScope)
PARTICIPATION_STATUSES: Final[tuple[ParticipationStatus, ...]] = get_args(ParticipationStatus)
SPASM_RESPONSES: Final[tuple[SpasmResponse, ...]] = get_args(SpasmResponse)

NAMING_CONVENTION: Final[dict[str, str]] = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> dt.datetime:
    """The current time, timezone-aware, in UTC."""
    return dt.datetime.now(dt.UTC)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """``DateTime(timezone=True)`` that always hands back aware UTC datetimes.

    SQLite has no time zones and returns naive values; PostgreSQL returns aware ones. Naive
    input is refused rather than guessed at.
    """

    impl = sa.DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Dialect) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to a UTCDateTime column; use an aware one")
        return value.astimezone(dt.UTC)

    def process_result_value(
        self, value: dt.datetime | None, dialect: Dialect
    ) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=dt.UTC)
        return value.astimezone(dt.UTC)


def _choice(values: tuple[str, ...], name: str, length: int = 16) -> sa.Enum:
    return sa.Enum(
        *values,
        name=name,
        native_enum=False,
        create_constraint=True,
        length=length,
        validate_strings=True,
    )


class Base(DeclarativeBase):
    metadata = sa.MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {  # noqa: RUF012 - SQLAlchemy reads this class attribute
        dt.datetime: UTCDateTime(),
        dict[str, Any]: sa.JSON(),
    }


class User(Base):
    __tablename__ = "users"

    id: Mapped[int] = mapped_column(primary_key=True)
    username: Mapped[str] = mapped_column(sa.String(64), unique=True)
    display_name: Mapped[str] = mapped_column(sa.String(128), default="")
    password_hash: Mapped[str] = mapped_column(sa.String(255))
    role: Mapped[Role] = mapped_column(_choice(ROLES, "user_role"))
    active: Mapped[bool] = mapped_column(default=True)
    failed_logins: Mapped[int] = mapped_column(default=0)
    locked_until: Mapped[dt.datetime | None]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    # TOTP second factor (backend.totp): the secret once enrolment began, sealed under a key
    # derived from the server's secret key (backend.secret_box), whether a code confirmed it,
    # and the last 30-s time step whose code signed in (a code works only once).
    totp_secret: Mapped[str | None] = mapped_column(sa.String(128))
    totp_enabled: Mapped[bool] = mapped_column(default=False, server_default=sa.false())
    totp_last_step: Mapped[int | None] = mapped_column(sa.BigInteger)


class ApiToken(Base):
    __tablename__ = "api_tokens"

    id: Mapped[int] = mapped_column(primary_key=True)
    user_id: Mapped[int] = mapped_column(sa.ForeignKey("users.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(sa.String(100))
    token_hash: Mapped[str] = mapped_column(sa.String(64), unique=True)
    prefix: Mapped[str] = mapped_column(sa.String(8))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    last_used_at: Mapped[dt.datetime | None]
    expires_at: Mapped[dt.datetime | None]
    revoked_at: Mapped[dt.datetime | None]


class WebSession(Base):
    __tablename__ = "web_sessions"

    id: Mapped[str] = mapped_column(sa.String(64), primary_key=True)
    user_id: Mapped[int] = mapped_column(sa.ForeignKey("users.id", ondelete="CASCADE"), index=True)
    csrf_token: Mapped[str] = mapped_column(sa.String(64))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    last_seen_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[dt.datetime]


class Subject(Base):
    __tablename__ = "subjects"

    id: Mapped[int] = mapped_column(primary_key=True)
    code: Mapped[str] = mapped_column(sa.String(64), unique=True)
    sex: Mapped[Sex | None] = mapped_column(_choice(SEXES, "subject_sex"))
    birth_year: Mapped[int | None]
    height_mm: Mapped[float | None]
    weight_kg: Mapped[float | None]
    thigh_length_mm: Mapped[float | None]
    calf_length_mm: Mapped[float | None]
    # Range-of-motion limits set by the therapist, degrees (controller.leg conventions);
    # null: the clinical norm (controller.leg's AAOS defaults).
    rom_hip_flexion_deg: Mapped[float | None]
    rom_hip_extension_deg: Mapped[float | None]
    rom_knee_flexion_deg: Mapped[float | None]
    rom_knee_extension_deg: Mapped[float | None]
    affected_side: Mapped[AffectedSide] = mapped_column(
        _choice(AFFECTED_SIDES, "subject_affected_side"), default="none"
    )
    # What the robot does on a spasm in this subject's sessions (controller.safety), unless a
    # plan's safety says otherwise.
    spasm_response: Mapped[SpasmResponse] = mapped_column(
        _choice(SPASM_RESPONSES, "subject_spasm_response"), default="hold", server_default="hold"
    )
    diagnosis: Mapped[str | None] = mapped_column(sa.Text)
    notes: Mapped[str | None] = mapped_column(sa.Text)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)
    erased_at: Mapped[dt.datetime | None]


class SubjectIdentity(Base):
    """Identifying details, kept apart from the pseudonymous subject row."""

    __tablename__ = "subject_identities"

    subject_id: Mapped[int] = mapped_column(
        sa.ForeignKey("subjects.id", ondelete="CASCADE"), primary_key=True
    )
    full_name: Mapped[str] = mapped_column(sa.String(200))
    date_of_birth: Mapped[dt.date | None]
    contact: Mapped[str | None] = mapped_column(sa.Text)


class Robot(Base):
    __tablename__ = "robots"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(sa.String(64), unique=True)
    token_hash: Mapped[str] = mapped_column(sa.String(64), unique=True)
    token_prefix: Mapped[str] = mapped_column(sa.String(8))
    device: Mapped[dict[str, Any] | None]
    software_version: Mapped[str | None] = mapped_column(sa.String(64))
    last_seen_at: Mapped[dt.datetime | None]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class TrainingSession(Base):
    __tablename__ = "training_sessions"

    id: Mapped[int] = mapped_column(primary_key=True)
    subject_id: Mapped[int] = mapped_column(
        sa.ForeignKey("subjects.id", ondelete="RESTRICT"), index=True
    )
    robot_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("robots.id", ondelete="SET NULL"), index=True
    )
    therapist_id: Mapped[int] = mapped_column(
        sa.ForeignKey("users.id", ondelete="RESTRICT"), index=True
    )
    mode: Mapped[SessionMode] = mapped_column(_choice(SESSION_MODES, "session_mode"))
    trajectory: Mapped[dict[str, Any]]
    direction: Mapped[SessionDirection | None] = mapped_column(
        _choice(SESSION_DIRECTIONS, "session_direction")
    )
    program: Mapped[dict[str, Any]]
    params_at_start: Mapped[dict[str, Any]]
    params_current: Mapped[dict[str, Any]]
    duration_target_s: Mapped[float | None]
    cycle_target: Mapped[int | None]
    status: Mapped[SessionStatus] = mapped_column(
        _choice(SESSION_STATUSES, "session_status"), default="planned", index=True
    )
    synthetic: Mapped[bool] = mapped_column(default=False)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    started_at: Mapped[dt.datetime | None]
    ended_at: Mapped[dt.datetime | None]
    summary: Mapped[dict[str, Any] | None]
    n_samples: Mapped[int] = mapped_column(default=0)
    first_tick: Mapped[int | None] = mapped_column(sa.BigInteger)
    last_tick: Mapped[int | None] = mapped_column(sa.BigInteger)
    checksum: Mapped[str | None] = mapped_column(sa.String(64))
    telemetry_complete: Mapped[bool | None]


class ParameterChange(Base):
    __tablename__ = "parameter_changes"

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(
        sa.ForeignKey("training_sessions.id", ondelete="CASCADE"), index=True
    )
    tick: Mapped[int] = mapped_column(sa.BigInteger)
    time_s: Mapped[float]
    before: Mapped[dict[str, Any]]
    after: Mapped[dict[str, Any]]
    source: Mapped[ParameterSource] = mapped_column(_choice(PARAMETER_SOURCES, "parameter_source"))
    changed_by_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("users.id", ondelete="SET NULL")
    )
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class SafetyEvent(Base):
    __tablename__ = "safety_events"

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(
        sa.ForeignKey("training_sessions.id", ondelete="CASCADE"), index=True
    )
    tick: Mapped[int] = mapped_column(sa.BigInteger)
    time_s: Mapped[float]
    kind: Mapped[str] = mapped_column(sa.String(64))
    value: Mapped[float | None]
    threshold: Mapped[float | None]
    message: Mapped[str] = mapped_column(sa.Text, default="")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


PROGRAM_EVENT_KINDS: Final = ("segment", "direction")
ProgramEventKind = Literal["segment", "direction"]


class ProgramEvent(Base):
    """A program event the controller reported: the start of a segment of a segmented program
    (``detail``: index, training, direction, label) or a change of a MOTomed session's
    direction (``detail``: direction, cause; ``by``: who asked, for a therapist's reversal).
    One per (session, tick, kind): a resent event is stored once."""

    __tablename__ = "program_events"
    __table_args__ = (sa.UniqueConstraint("session_id", "tick", "kind"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(
        sa.ForeignKey("training_sessions.id", ondelete="CASCADE"), index=True
    )
    tick: Mapped[int] = mapped_column(sa.BigInteger)
    time_s: Mapped[float]
    kind: Mapped[ProgramEventKind] = mapped_column(
        _choice(PROGRAM_EVENT_KINDS, "program_event_kind")
    )
    detail: Mapped[dict[str, Any]]
    by: Mapped[str | None] = mapped_column(sa.String(100))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class TelemetryChunk(Base):
    __tablename__ = "telemetry_chunks"
    __table_args__ = (
        sa.UniqueConstraint("session_id", "seq"),
        sa.Index("ix_telemetry_chunks_session_id_first_tick", "session_id", "first_tick"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(
        sa.ForeignKey("training_sessions.id", ondelete="CASCADE")
    )
    seq: Mapped[int]
    first_tick: Mapped[int] = mapped_column(sa.BigInteger)
    n_samples: Mapped[int]
    codec: Mapped[str] = mapped_column(sa.String(32))
    data: Mapped[bytes] = mapped_column(sa.LargeBinary)
    checksum: Mapped[str] = mapped_column(sa.String(64))
    received_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Questionnaire(Base):
    """The end-of-session answers: the paper's feeling (1-5), and beside it the Borg CR10
    exertion (0-10, in half steps) and the 0-10 pain rating (numeric rating scale), both NULL
    in answers stored before they were asked."""

    __tablename__ = "questionnaires"
    __table_args__ = (
        sa.CheckConstraint("score >= 1 AND score <= 5", name="score_range"),
        sa.CheckConstraint("borg_cr10 >= 0 AND borg_cr10 <= 10", name="borg_cr10_range"),
        sa.CheckConstraint("pain_nrs >= 0 AND pain_nrs <= 10", name="pain_nrs_range"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(
        sa.ForeignKey("training_sessions.id", ondelete="CASCADE"), unique=True
    )
    feeling: Mapped[Feeling] = mapped_column(_choice(FEELINGS, "questionnaire_feeling"))
    score: Mapped[int]
    borg_cr10: Mapped[float | None]
    pain_nrs: Mapped[int | None]
    comment: Mapped[str | None] = mapped_column(sa.Text)
    answered_by_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("users.id", ondelete="SET NULL")
    )
    answered_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class PatientViewToken(Base):
    """A view-only token for the patient's screen of one session (``backend.patient_view``):
    only its SHA-256 is kept. It expires, is revoked by the therapist or when the session ends,
    and cascades with the session."""

    __tablename__ = "patient_view_tokens"

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(
        sa.ForeignKey("training_sessions.id", ondelete="CASCADE"), index=True
    )
    issued_by_id: Mapped[int | None] = mapped_column(sa.ForeignKey("users.id", ondelete="SET NULL"))
    token_hash: Mapped[str] = mapped_column(sa.String(64), unique=True)
    prefix: Mapped[str] = mapped_column(sa.String(8))
    allow_stop: Mapped[bool] = mapped_column(default=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[dt.datetime]
    revoked_at: Mapped[dt.datetime | None]
    revoked_reason: Mapped[str | None] = mapped_column(sa.String(120))


class CareTeamMember(Base):
    """A therapist on a subject's care team: they (and admins) see its identifying details and
    free text and plan and run its sessions (``backend.care_team``)."""

    __tablename__ = "care_team_members"

    subject_id: Mapped[int] = mapped_column(
        sa.ForeignKey("subjects.id", ondelete="CASCADE"), primary_key=True
    )
    user_id: Mapped[int] = mapped_column(
        sa.ForeignKey("users.id", ondelete="CASCADE"), primary_key=True, index=True
    )
    added_by_id: Mapped[int | None] = mapped_column(sa.ForeignKey("users.id", ondelete="SET NULL"))
    added_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class AuditEvent(Base):
    """One audit row. Append-only: database triggers refuse UPDATE and DELETE (migration
    ``v0003_care_teams_audit_trail``), and ``row_hash`` chains each row to the one before
    (``backend.audit_chain``). ``actor_id`` and ``subject_id`` are plain ids, not foreign keys:
    a deleted user must not rewrite the rows that record what they did."""

    __tablename__ = "audit_events"
    __table_args__ = (
        sa.Index("ix_audit_events_object", "object_type", "object_id"),
        sa.Index("ix_audit_events_subject_id_at", "subject_id", "at"),
        sa.Index("ix_audit_events_actor_id_at", "actor_id", "at"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    actor_id: Mapped[int | None]
    actor: Mapped[str] = mapped_column(sa.String(128))
    action: Mapped[str] = mapped_column(sa.String(64))
    object_type: Mapped[str] = mapped_column(sa.String(64))
    object_id: Mapped[str | None] = mapped_column(sa.String(64))
    subject_id: Mapped[int | None]
    outcome: Mapped[AuditOutcome] = mapped_column(_choice(AUDIT_OUTCOMES, "audit_outcome"))
    detail: Mapped[dict[str, Any] | None]
    prev_hash: Mapped[str] = mapped_column(sa.String(64))
    row_hash: Mapped[str] = mapped_column(sa.String(64))


class AuditChainHead(Base):
    """The single row (id 1) naming the newest audit event and its hash. Writers update it
    first, which serialises them (a row lock on PostgreSQL, the write lock on SQLite) before
    they read the previous hash; verification compares it with the last row, so a deleted
    tail is detected too."""

    __tablename__ = "audit_chain_head"

    id: Mapped[int] = mapped_column(primary_key=True)
    last_event_id: Mapped[int | None]
    last_hash: Mapped[str] = mapped_column(sa.String(64))
    n_events: Mapped[int] = mapped_column(sa.BigInteger, default=0)


class ProgramTemplate(Base):
    """A named sequence of training segments (``controller.session.SegmentSpec`` dumps) a
    therapist plans sessions from: for one subject, or for the clinic (``subject_id`` NULL).
    Names are unique per scope: per subject, and among the clinic's (a partial index, since
    NULLs never collide in a plain unique constraint). Cascades with its subject."""

    __tablename__ = "program_templates"
    __table_args__ = (
        sa.UniqueConstraint("subject_id", "name"),
        sa.Index(
            "uq_program_templates_clinic_name",
            "name",
            unique=True,
            sqlite_where=sa.text("subject_id IS NULL"),
            postgresql_where=sa.text("subject_id IS NULL"),
        ),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(sa.String(80))
    subject_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("subjects.id", ondelete="CASCADE"), index=True
    )
    mode: Mapped[SessionMode] = mapped_column(_choice(SESSION_MODES, "program_template_mode"))
    segments: Mapped[list[dict[str, Any]]] = mapped_column(sa.JSON)
    notes: Mapped[str | None] = mapped_column(sa.Text)
    created_by_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("users.id", ondelete="SET NULL")
    )
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class ParticipationModel(Base):
    """One trained version of a participation model: per subject, or pooled (subject NULL).

    Written by ``backend.participation_service``: ``progress`` (0–1) while training, then the
    cross-validated ``evaluation`` of every candidate and the ``chosen_model`` (best MAE).
    """

    __tablename__ = "participation_models"

    id: Mapped[int] = mapped_column(primary_key=True)
    scope: Mapped[ParticipationScope] = mapped_column(
        _choice(PARTICIPATION_SCOPES, "participation_scope")
    )
    subject_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("subjects.id", ondelete="CASCADE"), index=True
    )
    version: Mapped[int]
    status: Mapped[ParticipationStatus] = mapped_column(
        _choice(PARTICIPATION_STATUSES, "participation_status"), default="training"
    )
    progress: Mapped[float] = mapped_column(default=0.0)
    message: Mapped[str] = mapped_column(sa.Text, default="")
    include_synthetic: Mapped[bool] = mapped_column(default=True)
    chosen_model: Mapped[str | None] = mapped_column(sa.String(32))
    n_sessions: Mapped[int] = mapped_column(default=0)
    training: Mapped[dict[str, Any] | None]
    evaluation: Mapped[dict[str, Any] | None]
    created_by_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("users.id", ondelete="SET NULL")
    )
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    finished_at: Mapped[dt.datetime | None]


class ParticipationPrediction(Base):
    """A model version's predicted score for one completed session (answered or not)."""

    __tablename__ = "participation_predictions"
    __table_args__ = (sa.UniqueConstraint("model_id", "session_id"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    model_id: Mapped[int] = mapped_column(
        sa.ForeignKey("participation_models.id", ondelete="CASCADE")
    )
    session_id: Mapped[int] = mapped_column(
        sa.ForeignKey("training_sessions.id", ondelete="CASCADE"), index=True
    )
    predicted_score: Mapped[float]
    in_training: Mapped[bool] = mapped_column(default=False)


class SessionDigest(Base):
    """What a subject's progress needs from an ended session's telemetry, computed once
    (``backend.progress``) rather than per request over every sample: the mechanical work and
    mean power of the active phase (``backend.session_summary.MechanicsTally``) and the hip and
    knee angles reached (null without a leg model). ``n_samples`` is the count it was computed
    from: telemetry that arrives later makes it stale and it is computed again."""

    __tablename__ = "session_digests"

    session_id: Mapped[int] = mapped_column(
        sa.ForeignKey("training_sessions.id", ondelete="CASCADE"), primary_key=True
    )
    n_samples: Mapped[int]
    work_j: Mapped[float]
    mean_power_w: Mapped[float | None]
    mechanics_active_s: Mapped[float]
    hip_min_deg: Mapped[float | None]
    hip_max_deg: Mapped[float | None]
    knee_min_deg: Mapped[float | None]
    knee_max_deg: Mapped[float | None]
    computed_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


#: Tables in an order in which each only references tables before it; delete in reverse.
TABLES_IN_DEPENDENCY_ORDER: Final[tuple[str, ...]] = tuple(
    table.name for table in Base.metadata.sorted_tables
)
