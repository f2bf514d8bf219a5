"""Building blocks shared by the schema families.

Every text a request body carries goes through :func:`backend.text.text_problem`: request
models check each of their string fields (also strings inside lists and dicts), so a new field
cannot forget it. A field whose type carries :data:`MULTILINE` also allows tab and line breaks
(:data:`MultiLineText`); all others are a single line. Numbers and flags are strict: ``true``
is not 1, ``"12"`` is not 12 and ``0`` is not false (a float field still takes an integer, and
an integer field a number without fraction, ``2.0``, as JSON Schema's ``integer`` does). The
JSON schema of every request model states these text rules as patterns.
"""

from __future__ import annotations

import datetime as dt
import functools
import types
from collections.abc import Iterator, Mapping, Sequence
from typing import Annotated, Any, ClassVar, Final, Self, Union, get_args, get_origin

from pydantic import (
    BaseModel,
    ConfigDict,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from backend.text import text_pattern, text_problem


class _Multiline:
    """Marker in a field's ``Annotated`` metadata: tab and line breaks are allowed."""

    def __repr__(self) -> str:
        return "MULTILINE"


MULTILINE: Final = _Multiline()
MultiLineText = Annotated[str, MULTILINE]


def _state_text_rules(schema: dict[str, Any], *, multiline: bool, stripped: bool = True) -> None:
    """Add the text pattern (``backend.text.text_pattern``) to every string schema in
    ``schema`` (a field's, with its ``anyOf`` arms, list items and object values) that has no
    pattern, enum or format of its own: the document states the rule the validator applies."""
    if not isinstance(schema, dict) or "$ref" in schema:
        return
    for arm in schema.get("anyOf", ()):
        _state_text_rules(arm, multiline=multiline, stripped=stripped)
    if isinstance(schema.get("items"), dict):
        _state_text_rules(schema["items"], multiline=multiline, stripped=stripped)
    if isinstance(schema.get("additionalProperties"), dict):
        _state_text_rules(schema["additionalProperties"], multiline=multiline, stripped=stripped)
        schema.setdefault("propertyNames", {"pattern": text_pattern(multiline=False)})
    if schema.get("type") == "string" and not {"pattern", "enum", "const", "format"} & set(schema):
        # Stripped text must keep a character once stripped; an unstripped one (a password)
        # counts its spaces.
        non_blank = stripped and int(schema.get("minLength", 0)) >= 1
        schema["pattern"] = text_pattern(multiline=multiline, non_blank=non_blank,
                                         stripped=stripped)  # fmt: skip


def request_json_schema(schema: dict[str, Any], model: type[BaseModel]) -> None:
    """``json_schema_extra`` of request models: the document states the text rule of each
    field and, for a :class:`ChangeModel`, what a change needs."""
    for name, field_schema in schema.get("properties", {}).items():
        if name in model.model_fields:
            _state_text_rules(field_schema, multiline=_multiline_field(model, name),
                              stripped=_stripped_field(model, name))  # fmt: skip
    if issubclass(model, RequestModel):
        model.complete_json_schema(schema)


def _stripped_field(model: type[BaseModel], name: str) -> bool:
    """Whether the field's text is stripped (the request default) rather than kept as typed."""
    metadata = [*model.model_fields[name].metadata]
    annotation = model.model_fields[name].annotation
    for arm in (annotation, *get_args(annotation)):
        if get_origin(arm) is Annotated:
            metadata.extend(get_args(arm)[1:])
    return all(getattr(meta, "strip_whitespace", None) is not False for meta in metadata)


REQUEST_CONFIG: Final = ConfigDict(
    extra="forbid", str_strip_whitespace=True, json_schema_extra=request_json_schema
)

Loc = tuple[str | int, ...]


def _json_name(value: object) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, int | float):
        return "a number"
    if value is None:
        return "null"
    return "a list" if isinstance(value, list) else "an object"


def json_type_problems(value: object, annotation: Any, loc: Loc = ()) -> Iterator[tuple[Loc, str]]:
    """Where ``value`` (parsed JSON) has the wrong JSON type for a number or flag of
    ``annotation``: a flag must be ``true``/``false``, an integer a JSON integer and a number
    a JSON number — never a string, and ``true`` is not 1 nor ``0`` false.

    Pydantic's lax mode would convert these; its strict mode would also refuse a JSON list for
    a tuple and an ISO string for a date, so the check is ours. Only numbers and flags are
    judged (inside unions, lists, tuples, dicts and nested models); everything else is left to
    pydantic. Yields (location, message) pairs, the location relative to ``value``.
    """
    origin = get_origin(annotation)
    if origin is Annotated:
        yield from json_type_problems(value, get_args(annotation)[0], loc)
    elif origin is Union or origin is types.UnionType:
        arms = [arm for arm in get_args(annotation) if arm is not type(None)]
        if value is None or not arms:
            return
        found = [list(json_type_problems(value, arm, loc)) for arm in arms]
        if all(found):
            yield found[0][0]
    elif annotation is bool:
        if not isinstance(value, bool):
            yield loc, f"must be true or false, not {_json_name(value)}"
    elif annotation is int:
        # JSON Schema's integer is a number without fraction: 2.0 is one, 2.5 is not.
        integral = isinstance(value, int) or (isinstance(value, float) and value.is_integer())
        if isinstance(value, bool) or not integral:
            yield loc, f"must be an integer, not {_json_name(value)}"
    elif annotation in (dt.date, dt.datetime):
        # Pydantic would take 0 as 1970-01-01: a date is an ISO 8601 string only.
        if not isinstance(value, str):
            yield loc, f"must be an ISO 8601 date string, not {_json_name(value)}"
    elif annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            yield loc, f"must be a number, not {_json_name(value)}"
    elif origin in (list, tuple, set, frozenset, Sequence) and isinstance(value, list):
        args = get_args(annotation)
        for index, item in enumerate(value):
            if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
                if index >= len(args):
                    return
                arm = args[index]
            else:
                arm = args[0] if args else Any
            yield from json_type_problems(item, arm, (*loc, index))
    elif origin in (dict, Mapping) and isinstance(value, dict):
        args = get_args(annotation)
        for key, item in value.items():
            yield from json_type_problems(item, args[1] if args else Any, (*loc, key))
    elif (
        isinstance(annotation, type)
        and issubclass(annotation, BaseModel)
        and isinstance(value, dict)
    ):
        yield from model_json_type_problems(value, annotation, loc)


def model_json_type_problems(
    value: Mapping[str, object], model: type[BaseModel], loc: Loc = ()
) -> Iterator[tuple[Loc, str]]:
    """:func:`json_type_problems` for each field of ``model`` present in ``value``."""
    for key, item in value.items():
        field = model.model_fields.get(key)
        if field is not None:
            yield from json_type_problems(item, field.annotation, (*loc, key))


def refuse_loose_json_types(model: type[BaseModel], data: object) -> object:
    """A model's before-validator body: raise a ValidationError locating every number or flag
    of the wrong JSON type in ``data`` (nested locations included), else return ``data``."""
    if not isinstance(data, dict):
        return data
    problems = list(model_json_type_problems(data, model))
    if problems:
        raise ValidationError.from_exception_data(
            model.__name__,
            [
                InitErrorDetails(
                    type=PydanticCustomError("json_type", message), loc=loc, input=_at(data, loc)
                )
                for loc, message in problems
            ],
        )
    return data


def _at(data: object, loc: Loc) -> object:
    for part in loc:
        data = data[part]  # type: ignore[index]
    return data


def check_texts(value: Any, *, multiline: bool) -> None:
    """Raise ValueError when ``value`` (a string, or strings in lists and dict keys/values)
    holds a character that cannot be stored (see :func:`backend.text.text_problem`)."""
    if isinstance(value, str):
        problem = text_problem(value, multiline=multiline)
        if problem:
            raise ValueError(problem)
    elif isinstance(value, dict):
        for key, item in value.items():
            check_texts(key, multiline=False)
            check_texts(item, multiline=multiline)
    elif isinstance(value, list | tuple | set | frozenset):
        for item in value:
            check_texts(item, multiline=multiline)


def _allows_lines(annotation: Any) -> bool:
    """Whether :data:`MULTILINE` marks ``annotation`` or a type inside it (``X | None``)."""
    if get_origin(annotation) is Annotated:
        base, *metadata = get_args(annotation)
        return any(meta is MULTILINE for meta in metadata) or _allows_lines(base)
    return any(_allows_lines(arg) for arg in get_args(annotation))


@functools.cache
def _multiline_field(model: type[BaseModel], name: str) -> bool:
    field = model.model_fields[name]
    return any(meta is MULTILINE for meta in field.metadata) or _allows_lines(field.annotation)


class RequestModel(BaseModel):
    """Base of request bodies: unknown fields are an error, strings are stripped and hold no
    control characters, numbers and flags are strict."""

    model_config = REQUEST_CONFIG

    @model_validator(mode="before")
    @classmethod
    def _strict_numbers(cls, data: object) -> object:
        return refuse_loose_json_types(cls, data)

    @classmethod
    def complete_json_schema(cls, schema: dict[str, Any]) -> None:
        """Add to the model's JSON schema what its validators enforce beyond the fields'
        own constraints (cross-field rules); called once the text patterns are in."""

    @field_validator("*", mode="after")
    @classmethod
    def _storable_text(cls, value: Any, info: ValidationInfo) -> Any:
        if info.field_name is None:
            return value
        check_texts(value, multiline=_multiline_field(cls, info.field_name))
        return value


class ChangeModel(RequestModel):
    """Base of a partial change (PATCH): absent fields stay, and a change that changes nothing
    is refused rather than stored.

    ``clearable`` names the fields whose ``null`` clears the stored value (a change); any other
    field is left out to keep its value, and its ``null`` is 422 (it would mean nothing).
    ``qualifiers`` name the fields that only qualify a change (a reason) and are no change
    alone. So ``{}`` or a qualifier alone is 422 ``nothing to change``. The document states all
    of it (:meth:`complete_json_schema`): non-nullable fields, and at least one change present.
    """

    clearable: ClassVar[frozenset[str]] = frozenset()
    qualifiers: ClassVar[frozenset[str]] = frozenset()

    @model_validator(mode="before")
    @classmethod
    def _null_only_clears(cls, data: object) -> object:
        if not isinstance(data, dict):
            return data
        nulls = [
            key
            for key, value in data.items()
            if value is None and key in cls.model_fields and key not in cls.clearable
        ]
        if nulls:
            raise ValidationError.from_exception_data(
                cls.__name__,
                [
                    InitErrorDetails(
                        type=PydanticCustomError(
                            "null_change", "must not be null: leave it out to keep it"
                        ),
                        loc=(key,),
                        input=None,
                    )
                    for key in nulls
                ],
            )
        return data

    @model_validator(mode="after")
    def _changes_something(self) -> Self:
        if not self.model_fields_set - self.qualifiers:
            raise ValueError(
                f"nothing to change: give at least one of {', '.join(self._changes())}"
            )
        return self

    @classmethod
    def _changes(cls) -> list[str]:
        return sorted(set(cls.model_fields) - cls.qualifiers)

    @classmethod
    def complete_json_schema(cls, schema: dict[str, Any]) -> None:
        """The change rules (see the class text): non-nullable fields, a change present."""
        for name, field_schema in schema.get("properties", {}).items():
            if name in cls.clearable or "anyOf" not in field_schema:
                continue
            arms = [arm for arm in field_schema["anyOf"] if arm != {"type": "null"}]
            if field_schema.get("default", 0) is None:
                del field_schema["default"]
            if len(arms) == 1:
                del field_schema["anyOf"]
                field_schema.update(arms[0])
            else:
                field_schema["anyOf"] = arms
        schema["minProperties"] = 1
        if cls.qualifiers:  # a qualifier alone is no change either
            schema["anyOf"] = [{"required": [name]} for name in cls._changes()]


class ResponseModel(BaseModel):
    """Base of response bodies, read from ORM objects."""

    model_config = ConfigDict(from_attributes=True)


class Message(BaseModel):
    detail: str
