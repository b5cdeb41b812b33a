"""JSON objects that hold a key twice: found without trusting the parser's choice.

Python's ``json`` keeps the last value of a repeated key; which one a sender meant is a guess, so
the service refuses such bodies (400) and the dataset reader such files. Pure functions over the
JSON text, shared by both.
"""

from __future__ import annotations

import json
import re
from typing import Any

#: one token of a JSON text for :func:`has_duplicate_key`: what lies before it (no quote, no
#: brace: numbers, commas, brackets, whitespace, literals), then a string (with the colon that
#: makes it a key) or a brace, or the end. Every alternative matches wherever the run before it
#: stops (an unterminated string runs to the end), so a scan is linear even for malformed input.
_TOKEN = re.compile(rb'[^"{}]*+(?:("[^"\\]*+(?:\\[\s\S]?[^"\\]*+)*+"?)(\s*+:)?|([{}])|\Z)')


def _key(token: bytes) -> str:
    """A key's string (a JSON string token, quotes included), escapes resolved."""
    if b"\\" not in token:
        return token[1:-1].decode("utf-8", "replace")
    try:
        return str(json.loads(token))
    except ValueError:
        return token.decode("utf-8", "replace")  # malformed: the JSON parser will say so


#: the most tokens :func:`has_duplicate_key` scans in Python; a body with more (not an event:
#: an event has a dozen) is checked by the C JSON parser instead
_SCAN_TOKENS = 20_000


def _scan(body: bytes) -> bool | None:
    """Whether some object holds a key twice, or None after ``_SCAN_TOKENS`` tokens."""
    stack: list[set[str] | None] = []
    for n, match in enumerate(_TOKEN.finditer(body)):
        if n > _SCAN_TOKENS:
            return None
        string, colon, brace = match.groups()
        if brace is not None:
            if brace == b"{":
                stack.append(None)  # its keys, once it has one
            elif stack:
                stack.pop()
        elif colon is not None and stack:
            key = _key(string)
            keys = stack[-1]
            if keys is None:
                stack[-1] = {key}
            elif key in keys:
                return True
            else:
                keys.add(key)
    return False


def has_duplicate_key(body: bytes) -> bool:
    """Whether some object of the JSON text ``body`` holds a key twice (False when it is not
    JSON: the parser reports that). A quick scan of strings and braces only, so a long array
    of numbers costs about what parsing it does."""
    quick = _scan(body)
    if quick is not None:
        return quick
    found = False

    def check(pairs: list[tuple[str, Any]]) -> None:
        nonlocal found
        if not found and len({key for key, _ in pairs}) != len(pairs):
            found = True

    try:
        json.loads(body, object_pairs_hook=check)
    except (ValueError, RecursionError):
        return False
    return found


class _Pairs(list[tuple[str, Any]]):
    """A JSON object as its (key, value) pairs, in order."""


def _first_duplicate(value: Any, path: str) -> str | None:
    if isinstance(value, _Pairs):
        seen: set[str] = set()
        for key, item in value:
            where = f"{path}.{key}" if path else key
            if key in seen:
                return where
            seen.add(key)
            found = _first_duplicate(item, where)
            if found is not None:
                return found
    elif isinstance(value, list):
        for i, item in enumerate(value):
            found = _first_duplicate(item, f"{path}[{i}]")
            if found is not None:
                return found
    return None


def duplicate_key(body: bytes) -> str | None:
    """The path of the first key that an object of the JSON text ``body`` holds twice
    (``sequence``, ``[3].sequence``, ``events[0].scoured``), or None (also when ``body`` is not
    JSON: the parser reports that)."""
    if not has_duplicate_key(body):
        return None
    try:
        doc = json.loads(body, object_pairs_hook=_Pairs)
    except (ValueError, RecursionError):
        return None
    return _first_duplicate(doc, "")
