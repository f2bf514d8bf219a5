"""Which characters a stored text may hold: one rule for every text the API accepts.

PostgreSQL refuses NUL in ``text`` and ``json`` values (psycopg raises ``DataError``), and no
encoding can store a lone UTF-16 surrogate; the other control characters are stored but are
never meant in a name or a note and hide text from whoever reads it later. So a text may hold
printable characters only, and a multi-line one (notes, comments) also tab, newline and
carriage return. Pure functions, no I/O: the schemas (``backend.schemas.common``) and the query
check (``backend.api.deps``) apply them.
"""

from __future__ import annotations

import re
from typing import Final

MULTILINE_ALLOWED: Final = "\t\n\r"

# C0 controls, DEL and C1 controls, as the inside of a character class in the syntax Python,
# ECMAScript and Rust's regex (the validator schemathesis and pydantic use) share.
_SINGLE_LINE_FORBIDDEN: Final = r"\u0000-\u001f\u007f-\u009f"
_MULTILINE_FORBIDDEN: Final = r"\u0000-\u0008\u000b\u000c\u000e-\u001f\u007f-\u009f"
# What stripping removes (Unicode White_Space, as pydantic's strip does), spelled out because
# the engines' ``\s`` differ (Python's also takes U+001C-U+001F).
_WHITE_SPACE: Final = (
    r"\t\n\u000b\u000c\r \u0085\u00a0\u1680\u2000-\u200a\u2028\u2029\u202f\u205f\u3000"
)
_SURROGATES: Final = r"\ud800-\udfff"
_FORBIDDEN: Final = re.compile(f"[{_SINGLE_LINE_FORBIDDEN}{_SURROGATES}]")
_FORBIDDEN_MULTILINE: Final = re.compile(f"[{_MULTILINE_FORBIDDEN}{_SURROGATES}]")


def text_pattern(*, multiline: bool, non_blank: bool = False, stripped: bool = True) -> str:
    """The JSON Schema ``pattern`` of the texts :func:`text_problem` accepts.

    Lone surrogates are refused too but are not in the pattern: Rust's regex (the validator of
    schemathesis) cannot name them, and no valid UTF-8 request holds one.

    Args:
        multiline: tab and line breaks allowed.
        non_blank: at least one character that is not white space (a required text whose
            surrounding white space is stripped before its length counts).
        stripped: the value is stripped of surrounding white space before it is judged (request
            bodies), so white space of any kind may surround it; query values are not.
    Returns:
        The pattern (a ``(?!\\n)`` after a query's ``$`` keeps Python's ``$`` from also matching
        before a final line break).
    """
    forbidden = _MULTILINE_FORBIDDEN if multiline else _SINGLE_LINE_FORBIDDEN
    core = f"[^{forbidden}]*"
    if non_blank:
        core = f"{core}[^{_WHITE_SPACE}{forbidden}]{core}"
    if stripped:
        return f"^[{_WHITE_SPACE}]*{core}[{_WHITE_SPACE}]*$"
    return f"^{core}$(?!\\n)"


def _describe(char: str) -> str:
    if char == "\x00":
        return "a NUL character (U+0000)"
    if "\ud800" <= char <= "\udfff":
        return f"a lone surrogate (U+{ord(char):04X})"
    return f"a control character (U+{ord(char):04X})"


def text_problem(value: str, *, multiline: bool = False) -> str | None:
    """Why ``value`` cannot be stored as text, or None when it can.

    Args:
        value: the text as received.
        multiline: whether tab, newline and carriage return are allowed (notes, comments).
    Returns:
        A message naming the first offending character and its position, e.g.
        ``"must not contain a NUL character (U+0000) (at character 2)"``.
    """
    match = (_FORBIDDEN_MULTILINE if multiline else _FORBIDDEN).search(value)
    if match is None:
        return None
    hint = "" if multiline else "; this field is a single line"
    if not multiline and match.group() in MULTILINE_ALLOWED:
        return f"must not contain tab or line breaks (at character {match.start() + 1}){hint}"
    return f"must not contain {_describe(match.group())} (at character {match.start() + 1})"
