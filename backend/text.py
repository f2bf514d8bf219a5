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

# C0 controls, DEL, C1 controls, and surrogates (which only a "\udXXX" JSON escape can make).
_FORBIDDEN: Final = re.compile(r"[\x00-\x1f\x7f-\x9f\ud800-\udfff]")
_FORBIDDEN_MULTILINE: Final = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f-\x9f\ud800-\udfff]")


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
