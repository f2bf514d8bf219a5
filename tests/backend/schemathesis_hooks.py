"""Schemathesis hooks for the live fuzz run (tests/backend/test_openapi_live.py), loaded by the
``st`` CLI through ``SCHEMATHESIS_HOOKS``.

The run authenticates with one admin's personal token, and a generated request may name that
token's id in ``DELETE /api/v1/auth/tokens/{token_id}``: revoking it would turn every later
request into a 401 and test nothing. Such a request is sent for an id that cannot exist
instead (still a real request, answered 404). The admin itself is safe without a hook: the
server refuses an admin's deactivating, demoting or deleting their own account (409).

The document states every input rule it can (``backend.schemas.common``, ``backend.openapi``);
a few rules depend on the date, so no fixed schema can state them and they stay in the server
only. The hook moves such values, which the schema admits and the server rightly refuses, into
what today allows — only values of the schema's own type and range, so a negative case stays
negative for the reason it was made:

- a ``birth_year`` after this year, a ``date_of_birth`` before 1900 or after today;
- a ``to`` not after ``from`` in the session, audit and progress filters (a cross-field rule);
- a program template's segment with a value of the right type in a field its training does
  not take (a passive segment's ``min_speed_mm_s``, an active one's ``speed_mm_s``, a passive
  one's ``params``) or a CPM template's segment with a direction (cross-field rules of
  ``controller.session.SegmentSpec`` and the route, 422 naming the field): the value is
  cleared (a PATCH that names no mode, whose template's mode is stored, gets no direction).
"""

from __future__ import annotations

import datetime as dt
import os
from typing import Any, Final

import schemathesis

#: The id of the token the run authenticates with (set by the test).
TOKEN_ID_ENV: Final = "HELRR_FUZZ_TOKEN_ID"
UNUSED_ID: Final = 2**31 - 1
_REVOKE_PATH: Final = "/api/v1/auth/tokens/{token_id}"


_BIRTH_PATHS: Final = frozenset({"/api/v1/subjects", "/api/v1/subjects/{subject_id}"})
_IDENTITY_PATH: Final = "/api/v1/subjects/{subject_id}/identity"
_RANGE_PATHS: Final = frozenset({
    "/api/v1/sessions", "/api/v1/audit", "/api/v1/audit/export.csv",
    "/api/v1/subjects/{subject_id}/progress",
})  # fmt: skip
_SCHEMA_MAX_BIRTH_YEAR: Final = 2100
_PROGRAM_PATHS: Final = frozenset({"/api/v1/programs", "/api/v1/programs/{template_id}"})
_TRAININGS: Final = frozenset({"passive", "active_assisted", "active"})
#: Which training takes which optional field of a segment (controller.session.SegmentSpec).
_SEGMENT_FIELDS: Final = {
    "speed_mm_s": frozenset({"passive"}),
    "min_speed_mm_s": frozenset({"active_assisted"}),
    "params": frozenset({"active_assisted", "active"}),
}


def _today() -> dt.date:
    return dt.datetime.now(dt.UTC).date()


def _within_today(body: dict[str, Any]) -> None:
    year = body.get("birth_year")
    # 2081.0 is a JSON Schema integer too.
    integral = type(year) is int or (type(year) is float and year.is_integer())
    if integral and _today().year < year <= _SCHEMA_MAX_BIRTH_YEAR:
        body["birth_year"] = _today().year
    born = body.get("date_of_birth")
    if isinstance(born, str):
        try:
            day = dt.date.fromisoformat(born)
        except ValueError:
            return  # not a date: whatever the case tests, not this rule
        if not dt.date(1900, 1, 1) <= day <= _today():
            body["date_of_birth"] = _today().isoformat()


def _bound(text: str, *, end: bool) -> dt.datetime | None:
    """A query bound as the server reads it (``backend.api.routes.sessions._start_of``)."""
    try:
        if len(text) == 10:
            day = dt.datetime.combine(dt.date.fromisoformat(text), dt.time(), tzinfo=dt.UTC)
            return day + dt.timedelta(days=1) if end else day
        moment = dt.datetime.fromisoformat(text)
    except ValueError:
        return None
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=dt.UTC)


def _forward_range(query: dict[str, Any]) -> None:
    start, stop = query.get("from"), query.get("to")
    if not (isinstance(start, str) and isinstance(stop, str)):
        return
    lower, upper = _bound(start, end=False), _bound(stop, end=True)
    if lower is not None and upper is not None and upper <= lower:
        del query["to"]


def _segments_as_their_training_takes(body: dict[str, Any], *, directions: bool) -> None:
    segments = body.get("segments")
    if not isinstance(segments, list):
        return
    for segment in segments:
        if not isinstance(segment, dict) or not isinstance(segment.get("training"), str):
            continue
        for name, trainings in _SEGMENT_FIELDS.items():
            value = segment.get(name)
            well_typed = (
                isinstance(value, dict)
                if name == "params"
                else (isinstance(value, int | float) and not isinstance(value, bool))
            )
            training = segment["training"]
            if well_typed and training in _TRAININGS and training not in trainings:
                segment[name] = None
        if not directions and segment.get("direction") in ("ccw", "cw"):
            segment["direction"] = None


def _today_only_rules(case: Any) -> None:
    body = case.body if isinstance(case.body, dict) else None
    if body is not None and case.path in _BIRTH_PATHS:
        _within_today(body)
        if case.path == "/api/v1/subjects" and isinstance(body.get("identity"), dict):
            _within_today(body["identity"])
    if body is not None and case.path == _IDENTITY_PATH:
        _within_today(body)
    if case.path in _RANGE_PATHS and isinstance(case.query, dict):
        _forward_range(case.query)
    if body is not None and case.path in _PROGRAM_PATHS:
        _segments_as_their_training_takes(body, directions=body.get("mode") == "motomed")


@schemathesis.hook
def before_call(context: Any, case: Any, kwargs: dict[str, Any]) -> None:
    _today_only_rules(case)
    own = os.environ.get(TOKEN_ID_ENV)
    if own is None or case.method.upper() != "DELETE" or case.path != _REVOKE_PATH:
        return
    if str((case.path_parameters or {}).get("token_id")) == own:
        case.path_parameters["token_id"] = UNUSED_ID
