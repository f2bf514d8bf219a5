"""Regression tests for the input defects of issue 10: characters PostgreSQL cannot store,
loose numbers and flags, and changes that change nothing. Each is a 422 naming the field, on
SQLite and on PostgreSQL (where a NUL used to be a 500 from psycopg's DataError)."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from typing import Annotated, Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import StringConstraints, TypeAdapter
from sqlalchemy.orm import Session

from backend.models import Robot
from backend.schemas.common import RequestModel
from backend.schemas.sessions import SessionCreate
from backend.text import text_pattern, text_problem
from tests.backend.conftest import UserClient
from tests.factories import make_session, make_subject, make_user

API = "/api/v1"


def _fields(response: Any) -> list[str]:
    """The names of the fields a 422 answer blames, without the source prefix."""
    assert response.status_code == 422, response.text
    names = []
    for error in response.json()["errors"]:
        loc = [str(part) for part in error["loc"]]
        if loc and loc[0] in {"body", "query", "path"}:
            loc = loc[1:]
        names.append(".".join(loc))
    return names


@pytest.mark.parametrize("char", ["\u0000", "\u0007", "\u001b", "\u007f", "\u0085"])
def test_text_problem_names_the_character(char: str) -> None:
    problem = text_problem(f"ab{char}c")
    assert problem is not None and "at character 3" in problem
    assert f"U+{ord(char):04X}" in problem
    assert text_problem(f"ab{char}c", multiline=True) is not None


def test_line_breaks_only_where_a_field_allows_them() -> None:
    assert text_problem("one\ttwo\r\nthree", multiline=True) is None
    assert text_problem("one\ntwo") == (
        "must not contain tab or line breaks (at character 4); this field is a single line"
    )
    assert text_problem("Zoë Ωmega 😀") is None


def test_nul_in_the_login_is_422_before_any_lookup(client: TestClient) -> None:
    response = client.post(f"{API}/auth/login", json={"username": "a\u0000b", "password": "x"})
    assert _fields(response) == ["username"]
    assert "NUL" in response.json()["detail"]


def test_subject_texts_refuse_control_characters(therapist_client: UserClient) -> None:
    base = {"code": "P-NUL"}
    for body, field in (
        ({**base, "notes": "a\u0000b"}, "notes"),
        ({**base, "diagnosis": "stroke\u0000"}, "diagnosis"),
        ({**base, "diagnosis": "stroke\nleft"}, "diagnosis"),
        ({**base, "identity": {"full_name": "Ada\u0000"}}, "identity.full_name"),
        ({**base, "identity": {"full_name": "Ada", "contact": "\u001b[31m"}}, "identity.contact"),
    ):
        assert _fields(therapist_client.post(f"{API}/subjects", json=body)) == [field]
    created = therapist_client.post(
        f"{API}/subjects", json={**base, "notes": "line one\n\tline two\r\nend"}
    )
    assert created.status_code == 201, created.text
    assert created.json()["notes"] == "line one\n\tline two\r\nend"
    subject_id = created.json()["id"]
    patch = therapist_client.patch(f"{API}/subjects/{subject_id}", json={"notes": "x\u0000"})
    assert _fields(patch) == ["notes"]
    identity = therapist_client.put(
        f"{API}/subjects/{subject_id}/identity", json={"full_name": "A\u0000B"}
    )
    assert _fields(identity) == ["full_name"]


def test_questionnaire_comment_refuses_nul_and_keeps_line_breaks(
    therapist_client: UserClient, db: Session
) -> None:
    row = make_session(db, status="completed")
    url = f"{API}/sessions/{row.id}/questionnaire"
    bad = therapist_client.put(url, json={"feeling": "stress", "comment": "hard\u0000"})
    assert _fields(bad) == ["comment"]
    good = therapist_client.put(url, json={"feeling": "stress", "comment": "hard\nbut fine"})
    assert good.status_code == 201, good.text
    assert good.json()["comment"] == "hard\nbut fine"


def test_display_names_refuse_nul(admin_client: UserClient, db: Session) -> None:
    body = {"username": "nul.user", "role": "therapist", "display_name": "N\u0000"}
    assert _fields(admin_client.post(f"{API}/users", json=body)) == ["display_name"]
    other = make_user(db, role="therapist")
    patch = admin_client.patch(f"{API}/users/{other.id}", json={"display_name": "\u0000"})
    assert _fields(patch) == ["display_name"]


@pytest.mark.parametrize("path", ["/subjects", "/users"])
def test_search_with_nul_is_422_naming_it(admin_client: UserClient, path: str) -> None:
    response = admin_client.get(f"{API}{path}", params={"search": "a\u0000b"})
    assert _fields(response) == ["search"]
    assert admin_client.get(f"{API}{path}", params={"search": "ab"}).status_code == 200


def _subclasses(cls: type) -> set[type]:
    found = set(cls.__subclasses__())
    for sub in list(found):
        found |= _subclasses(sub)
    return found


def test_every_request_body_goes_through_the_shared_checks(app: FastAPI) -> None:
    """A body model outside RequestModel would skip the text and number checks."""
    checked = {model.__name__ for model in _subclasses(RequestModel) | {SessionCreate}}
    bodies = set()
    for path_item in app.openapi()["paths"].values():
        for operation in path_item.values():
            content = operation.get("requestBody", {}).get("content", {})
            for media in content.values():
                ref = media["schema"].get("$ref") or media["schema"]["anyOf"][0]["$ref"]
                bodies.add(ref.rsplit("/", 1)[-1])
    assert len(bodies) > 10, bodies
    assert bodies <= checked, bodies - checked


# --- strict numbers and flags -------------------------------------------------------------


@pytest.mark.parametrize(
    ("value", "message"),
    [(True, "not a boolean"), ("12", "not a string"), (None, "not null")],
)
def test_a_parameter_change_takes_numbers_only(
    therapist_client: UserClient, db: Session, value: object, message: str
) -> None:
    row = make_session(db)
    url = f"{API}/sessions/{row.id}/parameters"
    response = therapist_client.post(url, json={"params": {"f_i_n": value}})
    assert _fields(response) == ["params.f_i_n"]
    assert message in response.json()["detail"]
    db.expire_all()
    assert row.params_current["f_i_n"] != 1.0 or value is not True
    assert therapist_client.post(url, json={"params": {"f_i_n": 12}}).status_code == 201


def test_a_planned_session_takes_numbers_only(therapist_client: UserClient, db: Session) -> None:
    subject = make_subject(db)
    body: dict[str, Any] = {"subject_id": subject.id, "mode": "motomed", "duration_s": 600}
    for bad, field in (
        ({"params": {"f_i_n": True}}, "params.f_i_n"),
        ({"duration_s": "600"}, "duration_s"),
        ({"synthetic": 1}, "synthetic"),
        ({"subject_id": str(subject.id)}, "subject_id"),
        ({"program": {"warmup_s": False}}, "program.warmup_s"),
    ):
        response = therapist_client.post(f"{API}/sessions", json={**body, **bad})
        assert _fields(response) == [field], bad
    assert therapist_client.post(f"{API}/sessions", json=body).status_code == 201


def test_flags_and_integers_are_strict(therapist_client: UserClient, db: Session) -> None:
    subject = make_subject(db)
    train = therapist_client.post(
        f"{API}/subjects/{subject.id}/participation", json={"include_synthetic": 0}
    )
    assert _fields(train) == ["include_synthetic"]
    create = therapist_client.post(f"{API}/subjects", json={"code": "S-9", "birth_year": "1950"})
    assert _fields(create) == ["birth_year"]
    row = make_session(db, status="completed")
    score = therapist_client.put(f"{API}/sessions/{row.id}/questionnaire", json={"score": True})
    assert _fields(score) == ["score"]


def test_an_empty_change_is_422_and_stores_nothing(admin_client: UserClient, db: Session) -> None:
    subject = make_subject(db)
    before = subject.updated_at
    session = make_session(db)
    other = make_user(db, role="therapist")
    for url, body in (
        (f"{API}/subjects/{subject.id}", {}),
        (f"{API}/users/{other.id}", {}),
        (f"{API}/sessions/{session.id}", {}),
        (f"{API}/sessions/{session.id}", {"reason": "only a reason"}),
    ):
        response = admin_client.patch(url, json=body)
        assert response.status_code == 422, (url, body, response.text)
        assert "nothing to change" in response.json()["detail"]
    empty = admin_client.post(f"{API}/sessions/{session.id}/parameters", json={})
    assert empty.status_code == 422 and "nothing to change" in empty.json()["detail"]
    db.expire_all()
    assert subject.updated_at == before
    cleared = admin_client.patch(f"{API}/subjects/{subject.id}", json={"notes": None})
    assert cleared.status_code == 200, cleared.text


def test_a_null_that_would_clear_nothing_is_422_naming_the_field(
    admin_client: UserClient, db: Session
) -> None:
    other = make_user(db, role="therapist")
    session = make_session(db)
    for url, body, field in (
        (f"{API}/users/{other.id}", {"role": None}, "role"),
        (f"{API}/users/{other.id}", {"active": None, "display_name": "X"}, "active"),
        (f"{API}/sessions/{session.id}", {"status": None, "robot_id": None}, "status"),
    ):
        response = admin_client.patch(url, json=body)
        assert response.status_code == 422, (url, body, response.text)
        assert _fields(response) == [field]
        assert "leave it out to keep it" in response.json()["detail"]


def test_an_integer_field_takes_a_number_without_fraction_as_json_schema_does(
    therapist_client: UserClient, admin_client: UserClient
) -> None:
    # 1950.0 is an integer in JSON Schema; 1950.5 is not.
    made = therapist_client.post(f"{API}/subjects", json={"code": "S-INT", "birth_year": 1950.0})
    assert made.status_code == 201 and made.json()["birth_year"] == 1950
    half = therapist_client.post(f"{API}/subjects", json={"code": "S-HALF", "birth_year": 1950.5})
    assert _fields(half) == ["birth_year"]
    token = admin_client.post(f"{API}/auth/tokens", json={"name": "t", "expires_in_days": 2.0})
    assert token.status_code == 201, token.text


def test_a_robots_report_keeps_line_breaks_but_not_nul(
    robot_client: TestClient, robot: Robot, db: Session
) -> None:
    row = make_session(db, robot=robot, status="running")
    url = f"{API}/robot/sessions/{row.id}/events"
    event = {"type": "safety", "tick": 5, "time_s": 0.01, "kind": "spasm", "value": 130.0,
             "threshold": 120.0}  # fmt: skip
    bad = robot_client.post(url, json={"events": [{**event, "message": "a\u0000b"}]})
    assert bad.status_code == 422 and "NUL" in bad.json()["detail"]
    good = robot_client.post(url, json={"events": [{**event, "message": "line one\nline two"}]})
    assert good.status_code < 300, good.text


def test_the_schema_says_an_empty_change_is_refused(app: FastAPI) -> None:
    schemas = app.openapi()["components"]["schemas"]
    for name in ("SubjectUpdate", "UserUpdate", "SessionUpdate"):
        assert schemas[name]["minProperties"] == 1, name


# --- the document states the rules ------------------------------------------------------------

_STRIP: TypeAdapter[str] = TypeAdapter(Annotated[str, StringConstraints(strip_whitespace=True)])
_SPECIAL = [
    "a\nb",
    "a\n",
    " a ",
    "\ta",
    "\x85a",
    "a\x00",
    "\x1ca",
    "\u3000",
    "\U0001f600",
    "   ",
    "",
]
# No lone surrogates: the pattern leaves them to the server (see ``text_pattern``).
_TEXTS = st.text(st.characters(exclude_categories=["Cs"]), max_size=12) | st.sampled_from(_SPECIAL)


@settings(max_examples=400, deadline=None)
@given(text=_TEXTS, multiline=st.booleans(), non_blank=st.booleans())
def test_the_documented_text_pattern_admits_exactly_what_the_server_stores(
    text: str, multiline: bool, non_blank: bool
) -> None:
    # Query values are judged as sent; body texts once stripped (REQUEST_CONFIG).
    raw = re.search(text_pattern(multiline=multiline, stripped=False), text) is not None
    assert raw == (text_problem(text, multiline=multiline) is None)
    stripped = _STRIP.validate_python(text)  # as request models strip (Unicode White_Space)
    pattern = text_pattern(multiline=multiline, non_blank=non_blank)
    body_ok = text_problem(stripped, multiline=multiline) is None and (stripped or not non_blank)
    assert (re.search(pattern, text) is not None) == bool(body_ok)


def _string_schemas(schema: Any) -> Iterator[dict[str, Any]]:
    if isinstance(schema, dict):
        if schema.get("type") == "string" and not {"enum", "const", "format"} & set(schema):
            yield schema
        for value in schema.values():
            yield from _string_schemas(value)
    elif isinstance(schema, list):
        for value in schema:
            yield from _string_schemas(value)


def test_every_text_the_api_takes_states_the_text_rule(client: TestClient) -> None:
    document = client.get("/openapi.json").json()
    components = document["components"]["schemas"]
    bodies = [
        operation["requestBody"]["content"]
        for operations in document["paths"].values()
        for operation in operations.values()
        if "requestBody" in operation
    ]
    request_models: dict[str, Any] = {}
    pending = re.findall(r'"#/components/schemas/([^"]+)"', json.dumps(bodies))
    while pending:  # every model a request body reaches
        name = pending.pop()
        if name not in request_models:
            request_models[name] = components[name]
            pending += re.findall(r'"#/components/schemas/([^"]+)"', json.dumps(components[name]))
    queries = [
        parameter["schema"]
        for operations in document["paths"].values()
        for operation in operations.values()
        for parameter in operation.get("parameters", [])
        if parameter["in"] == "query"
    ]
    texts = list(_string_schemas([*request_models.values(), *queries]))
    assert len(texts) > 30
    for schema in texts:
        assert "pattern" in schema, schema
        assert re.search(schema["pattern"], "a\x00b") is None, schema
    user_update = document["components"]["schemas"]["UserUpdate"]
    assert user_update["minProperties"] == 1
    assert "anyOf" not in user_update["properties"]["role"]  # null is no change: not admitted
    session_update = document["components"]["schemas"]["SessionUpdate"]
    assert {"required": ["status"]} in session_update["anyOf"]  # a reason alone changes nothing


def test_query_flags_and_times_are_strict(admin_client: UserClient) -> None:
    for url, name in (
        (f"{API}/subjects?include_erased=0", "include_erased"),
        (f"{API}/subjects?include_erased=yes", "include_erased"),
        (f"{API}/sessions?synthetic=1", "synthetic"),
        (f"{API}/sessions?from=0.5", "from"),
        (f"{API}/audit?to=1700000000", "to"),
    ):
        assert _fields(admin_client.get(url)) == [name], url
    for url in (
        f"{API}/subjects?include_erased=true",
        f"{API}/sessions?synthetic=false&from=2026-12-01&to=2026-12-02T08:00:00Z",
        f"{API}/audit?from=2026-12-01",
    ):
        assert admin_client.get(url).status_code == 200, url


def test_audit_filters_combine_and_an_unknown_subject_code_is_404(
    admin_client: UserClient, db: Session
) -> None:
    subject = make_subject(db)
    other = make_subject(db)
    assert admin_client.get(f"{API}/subjects/{subject.id}").status_code == 200
    both = admin_client.get(f"{API}/audit?subject_id={other.id}&subject_code={subject.code}")
    assert both.status_code == 200 and both.json()["count"] == 0
    same = admin_client.get(f"{API}/audit?subject_id={subject.id}&subject_code={subject.code}")
    assert same.json()["count"] >= 1
    unknown = admin_client.get(f"{API}/audit?subject_code=NO-SUCH-CODE")
    assert unknown.status_code == 404 and "NO-SUCH-CODE" in unknown.json()["detail"]


def test_a_date_is_an_iso_string_never_a_number(therapist_client: UserClient, db: Session) -> None:
    subject = make_subject(db)
    url = f"{API}/subjects/{subject.id}/identity"
    refused = therapist_client.put(url, json={"full_name": "A B", "date_of_birth": 0})
    assert _fields(refused) == ["date_of_birth"]  # not 1970-01-01
    taken = therapist_client.put(url, json={"full_name": "A B", "date_of_birth": "1950-03-04"})
    assert taken.status_code == 200, taken.text
