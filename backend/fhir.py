"""HL7 FHIR R4 bundles of training sessions, for a hospital's electronic health record.

:func:`session_bundle` and :func:`subject_bundle` build a ``Bundle`` of type ``collection``
(plain JSON-ready dicts; ``tests/backend/test_fhir.py`` validates every resource with the
third-party ``fhir.resources`` models and parses our JSON back). The mapping, field by field,
is the table in ``docs/api.md``:

- ``Patient`` — the subject's pseudonymous code as an identifier in the installation's system
  (``{system}/subject-code``), sex, birth year; name and date of birth only when the caller
  asked for identity and may see it (never for researchers).
- ``Device`` — the robot: its name, the device file's name and version, the controller's
  software version.
- ``Practitioner`` — the therapist who planned the session (username and display name).
- ``Procedure`` — the session: status, period, performer, the device used, and a code of the
  installation's code system for robot-assisted lower-limb training (no SNOMED CT code is
  asserted: none could be confirmed for this procedure without the licensed browser, so the
  installation's own code stands, with its text).
- ``Observation`` — cycles, cadence, active time, mean pedal speed, path tracking error (RMS),
  and the features of the filtered contact force (MAV, RMS, VAR, ZC as components), in UCUM
  units; mean power when the session's summary has it.
- ``Observation`` (category ``survey``) — the Borg CR10 exertion, LOINC 82289-0 "Rating of
  perceived exertion [Score]" (the 0-10 rating of perceived exertion; LOINC has no term
  naming the CR10 itself, so the text says it), and the pain rating, LOINC 72514-3 "Pain
  severity - 0-10 verbal numeric rating [Score] - Reported"; no SNOMED CT codes are asserted.
- ``QuestionnaireResponse`` — the five-feeling answer (and the comment, where free text may be
  read), against the ``Questionnaire`` of :func:`participation_questionnaire`.

Nothing here reads the database itself: the callers pass the rows.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

from backend.models import (
    Questionnaire,
    Robot,
    Subject,
    SubjectIdentity,
    TrainingSession,
    User,
)
from backend.schemas.questionnaires import FEELING_SCORES

__all__ = [
    "QUESTIONNAIRE_ID",
    "SessionParts",
    "participation_questionnaire",
    "session_bundle",
    "subject_bundle",
]

UCUM: Final = "http://unitsofmeasure.org"
OBSERVATION_CATEGORY: Final = "http://terminology.hl7.org/CodeSystem/observation-category"
ACTIVITY: Final = {"system": OBSERVATION_CATEGORY, "code": "activity", "display": "Activity"}
QUESTIONNAIRE_ID: Final = "helrr-participation"
LOINC: Final = "http://loinc.org"
SURVEY: Final = {"system": OBSERVATION_CATEGORY, "code": "survey", "display": "Survey"}
# Answer field → (LOINC code, LOINC display, text).
_RATINGS: Final[tuple[tuple[str, str, str, str], ...]] = (
    ("borg_cr10", "82289-0", "Rating of perceived exertion [Score]",
     "Exertion, Borg CR10 (0-10)"),
    ("pain_nrs", "72514-3", "Pain severity - 0-10 verbal numeric rating [Score] - Reported",
     "Pain during the session (0-10)"),
)  # fmt: skip
PROCEDURE_CODE: Final = "robot-assisted-lower-limb-training"

_PROCEDURE_STATUS: Final[Mapping[str, str]] = {
    "planned": "preparation",
    "running": "in-progress",
    "paused": "on-hold",
    "completed": "completed",
    "fault": "stopped",
    "aborted": "stopped",
}
_GENDER: Final[Mapping[str, str]] = {"male": "male", "female": "female", "other": "other"}

# Observation code → (display, summary key, UCUM code, unit text).
_RESULTS: Final[tuple[tuple[str, str, str, str, str], ...]] = (
    ("cycles", "Training cycles completed", "cycles", "{cycle}", "cycles"),
    ("active-time", "Active training time", "active_s", "s", "s"),
    ("cadence", "Cadence", "cadence", "{cycle}/min", "cycles/min"),
    ("mean-pedal-speed", "Mean pedal speed", "mean_speed_mm_s", "mm/s", "mm/s"),
    ("tracking-error-rms", "Path tracking error (RMS)", "rms_error_mm", "mm", "mm"),
    ("mean-power", "Mean mechanical power", "mean_power_w", "W", "W"),
)
_FEATURES: Final[tuple[tuple[str, str, str, str, str], ...]] = (
    ("mcf-mav", "Mean absolute value of the contact force", "mav_n", "N", "N"),
    ("mcf-rms", "Root mean square of the contact force", "rms_n", "N", "N"),
    ("mcf-var", "Variance of the contact force (Eq. 21)", "var_n2", "N2", "N²"),
    ("mcf-zc", "Zero crossings of the contact force", "zc", "{count}", "crossings"),
)


@dataclass(frozen=True)
class SessionParts:
    """The rows one session's resources are built from."""

    session: TrainingSession
    therapist: User | None
    robot: Robot | None
    answer: Questionnaire | None


def _instant(value: dt.datetime | None) -> str | None:
    if value is None:
        return None
    if value.tzinfo is None:
        value = value.replace(tzinfo=dt.UTC)
    return value.isoformat()


def _period(row: TrainingSession) -> dict[str, Any]:
    return _drop_none({"start": _instant(row.started_at), "end": _instant(row.ended_at)})


def _drop_none(resource: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in resource.items() if v is not None and v not in ([], {})}


def _entry(system: str, resource: dict[str, Any]) -> dict[str, Any]:
    return {"fullUrl": f"{system}/fhir/{resource['resourceType']}/{resource['id']}",
            "resource": resource}  # fmt: skip


def _ref(resource_type: str, resource_id: str, display: str | None = None) -> dict[str, Any]:
    return _drop_none({"reference": f"{resource_type}/{resource_id}", "display": display})


def _patient(
    system: str, subject: Subject, identity: SubjectIdentity | None
) -> dict[str, Any]:
    resource: dict[str, Any] = {
        "resourceType": "Patient",
        "id": f"subject-{subject.id}",
        "identifier": [
            {"use": "secondary", "system": f"{system}/subject-code", "value": subject.code}
        ],
        "gender": _GENDER.get(subject.sex or "", "unknown"),
        "birthDate": str(subject.birth_year) if subject.birth_year else None,
    }
    if identity is not None:
        resource["name"] = [{"text": identity.full_name}]
        if identity.date_of_birth is not None:
            resource["birthDate"] = identity.date_of_birth.isoformat()
    return _drop_none(resource)


def _device(system: str, robot: Robot) -> dict[str, Any]:
    device_file = robot.device or {}
    version = [
        {"type": {"text": "device file"}, "value": str(device_file["version"])}
        if device_file.get("version") is not None else None,
        {"type": {"text": "controller software"}, "value": robot.software_version}
        if robot.software_version else None,
    ]  # fmt: skip
    names = [{"name": robot.name, "type": "user-friendly-name"}]
    if device_file.get("name"):
        names.append({"name": str(device_file["name"]), "type": "model-name"})
    return _drop_none({
        "resourceType": "Device",
        "id": f"robot-{robot.id}",
        "identifier": [{"system": f"{system}/robot", "value": robot.name}],
        "deviceName": names,
        "type": {"text": "lower-limb rehabilitation robot (HE-LRR)"},
        "version": [v for v in version if v is not None],
    })  # fmt: skip


def _practitioner(system: str, user: User) -> dict[str, Any]:
    return _drop_none({
        "resourceType": "Practitioner",
        "id": f"user-{user.id}",
        "identifier": [{"system": f"{system}/user", "value": user.username}],
        "name": [{"text": user.display_name}] if user.display_name else None,
    })  # fmt: skip


def _quantity(value: float, unit: str, code: str) -> dict[str, Any]:
    return {"value": value, "unit": unit, "system": UCUM, "code": code}


def _code(system: str, code: str, display: str) -> dict[str, Any]:
    return {"coding": [{"system": f"{system}/CodeSystem/observation", "code": code,
                        "display": display}], "text": display}  # fmt: skip


def _observations(system: str, parts: SessionParts, patient_ref: dict[str, Any]) -> list[Any]:
    row, summary = parts.session, parts.session.summary or {}
    values = dict(summary)
    values.setdefault("active_s", summary.get("duration_s"))
    base: dict[str, Any] = {
        "resourceType": "Observation",
        "status": "final",
        "category": [{"coding": [ACTIVITY]}],
        "subject": patient_ref,
        "partOf": [_ref("Procedure", f"session-{row.id}")],
        "effectivePeriod": _period(row),
        "device": _ref("Device", f"robot-{row.robot_id}") if parts.robot else None,
    }
    active, cycles = values.get("active_s"), values.get("cycles")
    if active and cycles is not None and float(active) > 0.0:
        values["cadence"] = 60.0 * float(cycles) / float(active)
    out = []
    for code, display, key, ucum, unit in _RESULTS:
        if values.get(key) is not None:
            quantity = _quantity(float(values[key]), unit, ucum)
            observation = {**base, "id": f"session-{row.id}-{code}",
                           "code": _code(system, code, display), "valueQuantity": quantity}
            out.append(_drop_none(observation))
    components = [
        {"code": _code(system, code, display),
         "valueQuantity": _quantity(float(values[key]), unit, ucum)}
        for code, display, key, ucum, unit in _FEATURES
        if values.get(key) is not None
    ]
    if components:
        display = "Features of the filtered man-machine contact force"
        observation = {**base, "id": f"session-{row.id}-mcf-features",
                       "code": _code(system, "mcf-features", display), "component": components}
        out.append(_drop_none(observation))
    return out


def _ratings(parts: SessionParts, patient_ref: dict[str, Any]) -> list[dict[str, Any]]:
    """The end-of-session exertion and pain ratings as LOINC-coded Observations."""
    answer, row = parts.answer, parts.session
    if answer is None:
        return []
    out = []
    for field, code, display, text in _RATINGS:
        value = getattr(answer, field)
        if value is None:
            continue
        out.append({
            "resourceType": "Observation",
            "id": f"session-{row.id}-{field.replace('_', '-')}",
            "status": "final",
            "category": [{"coding": [SURVEY]}],
            "code": {"coding": [{"system": LOINC, "code": code, "display": display}],
                     "text": text},
            "subject": patient_ref,
            "partOf": [_ref("Procedure", f"session-{row.id}")],
            "effectiveDateTime": _instant(answer.answered_at),
            "valueQuantity": _quantity(float(value), "score", "{score}"),
        })  # fmt: skip
    return out


def _procedure(system: str, parts: SessionParts, patient_ref: dict[str, Any]) -> dict[str, Any]:
    row = parts.session
    mode = "MOTOmed (circle)" if row.mode == "motomed" else "CPM (line)"
    performer = (
        [{"actor": _ref("Practitioner", f"user-{parts.therapist.id}",
                        parts.therapist.display_name or parts.therapist.username)}]
        if parts.therapist is not None else None
    )  # fmt: skip
    return _drop_none({
        "resourceType": "Procedure",
        "id": f"session-{row.id}",
        "identifier": [{"system": f"{system}/session", "value": str(row.id)}],
        "status": _PROCEDURE_STATUS.get(row.status, "unknown"),
        "code": {"coding": [{"system": f"{system}/CodeSystem/procedure", "code": PROCEDURE_CODE,
                             "display": "Robot-assisted lower-limb training"}],
                 "text": f"Robot-assisted lower-limb active training, {mode}"},
        "subject": patient_ref,
        "performedPeriod": _period(row),
        "performer": performer,
        "focalDevice": [{"manipulated": _ref("Device", f"robot-{parts.robot.id}")}]
        if parts.robot is not None else None,
        "note": [{"text": "a simulated session (synthetic data)"}] if row.synthetic else None,
    })  # fmt: skip


def _response(
    system: str, parts: SessionParts, patient_ref: dict[str, Any], *, free_text: bool
) -> dict[str, Any] | None:
    answer = parts.answer
    if answer is None:
        return None
    items: list[dict[str, Any]] = [{
        "linkId": "feeling",
        "text": "How did the training feel?",
        "answer": [{"valueCoding": {"system": f"{system}/CodeSystem/participation-feeling",
                                    "code": str(answer.score), "display": answer.feeling}}],
    }]  # fmt: skip
    if free_text and answer.comment:
        items.append({"linkId": "comment", "text": "Comment",
                      "answer": [{"valueString": answer.comment}]})  # fmt: skip
    return _drop_none({
        "resourceType": "QuestionnaireResponse",
        "id": f"session-{parts.session.id}-questionnaire",
        "questionnaire": f"{system}/fhir/Questionnaire/{QUESTIONNAIRE_ID}",
        "status": "completed",
        "subject": patient_ref,
        "basedOn": None,
        "partOf": [_ref("Procedure", f"session-{parts.session.id}")],
        "authored": _instant(answer.answered_at),
        "item": items,
    })  # fmt: skip


def participation_questionnaire(system: str) -> dict[str, Any]:
    """The ``Questionnaire`` of the paper's five-feeling item (and the free comment)."""
    options = [
        {"valueCoding": {"system": f"{system}/CodeSystem/participation-feeling",
                         "code": str(score), "display": feeling}}
        for feeling, score in sorted(FEELING_SCORES.items(), key=lambda kv: kv[1])
    ]  # fmt: skip
    return {
        "resourceType": "Questionnaire",
        "id": QUESTIONNAIRE_ID,
        "url": f"{system}/fhir/Questionnaire/{QUESTIONNAIRE_ID}",
        "version": "1",
        "name": "HELRRParticipation",
        "title": "Active participation after a training session (Tian et al. 2024, §3.3)",
        "status": "active",
        "subjectType": ["Patient"],
        "item": [
            {"linkId": "feeling", "text": "How did the training feel?", "type": "choice",
             "required": True, "answerOption": options},
            {"linkId": "comment", "text": "Comment", "type": "text", "required": False},
        ],
    }  # fmt: skip


def _bundle(system: str, bundle_id: str, resources: Sequence[dict[str, Any]],
            now: dt.datetime) -> dict[str, Any]:  # fmt: skip
    unique: dict[tuple[str, str], dict[str, Any]] = {}
    for resource in resources:
        unique.setdefault((resource["resourceType"], resource["id"]), resource)
    return {
        "resourceType": "Bundle",
        "id": bundle_id,
        "type": "collection",
        "timestamp": _instant(now),
        "entry": [_entry(system, r) for r in unique.values()],
    }


def _session_resources(
    system: str, parts: SessionParts, patient_ref: dict[str, Any], *, free_text: bool
) -> list[dict[str, Any]]:
    resources: list[dict[str, Any]] = []
    if parts.robot is not None:
        resources.append(_device(system, parts.robot))
    if parts.therapist is not None:
        resources.append(_practitioner(system, parts.therapist))
    resources.append(_procedure(system, parts, patient_ref))
    resources.extend(_observations(system, parts, patient_ref))
    resources.extend(_ratings(parts, patient_ref))
    response = _response(system, parts, patient_ref, free_text=free_text)
    if response is not None:
        resources.append(response)
    return resources


def session_bundle(
    system: str, subject: Subject, parts: SessionParts, *, identity: SubjectIdentity | None,
    free_text: bool, now: dt.datetime,
) -> dict[str, Any]:  # fmt: skip
    """One session's ``Bundle`` (``identity``: None for the pseudonymous form)."""
    patient = _patient(system, subject, identity)
    patient_ref = _ref("Patient", patient["id"], subject.code)
    resources = [patient, *_session_resources(system, parts, patient_ref, free_text=free_text)]
    return _bundle(system, f"session-{parts.session.id}", resources, now)


def subject_bundle(
    system: str, subject: Subject, sessions: Sequence[SessionParts], *,
    identity: SubjectIdentity | None, free_text: bool, now: dt.datetime,
) -> dict[str, Any]:  # fmt: skip
    """A subject's ``Bundle``: the patient and every session's resources, in session order."""
    patient = _patient(system, subject, identity)
    patient_ref = _ref("Patient", patient["id"], subject.code)
    resources = [patient]
    for parts in sessions:
        resources.extend(_session_resources(system, parts, patient_ref, free_text=free_text))
    return _bundle(system, f"subject-{subject.id}", resources, now)
