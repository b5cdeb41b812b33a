"""``service.jsonkeys.duplicate_key``: the scan that finds a key held twice by one object."""

from __future__ import annotations

import json

import pytest

from service import jsonkeys


@pytest.mark.parametrize(
    ("text", "path"),
    [
        (b'{"sequence": 1, "sequence": 5}', "sequence"),
        (b'{"a": {"b": 1, "b": 2}}', "a.b"),
        (b'[{"a": 1}, {"a": 1, "x": [1, 2], "a": 3}]', "[1].a"),
        (b'{"a": 1, "\\u0061": 2}', "a"),  # the same key, escaped
        (b'{"x": "a\\\\", "x": 1}', "x"),  # a string ending in an escaped backslash
        (b'{"a": "{\\"a\\": 1}", "b": {"a": 1}}', None),  # braces and quotes inside a string
        (b'{"events": [{"s": 1}, {"s": 2}], "s": 3}', None),  # equal keys, other objects
        (b'{"a": "a", "b": "a"}', None),  # equal values are no keys
        (b'{"a": 1, "a":', None),  # not JSON: the parser says so
        (b'"' * 10_001, None),
        (b"{" * 100_000, None),  # too deep for the parser: it says so
    ],
)
def test_duplicate_key(text: bytes, path: str | None) -> None:
    assert jsonkeys.duplicate_key(text) == path


def test_a_body_of_many_tokens_is_checked_by_the_parser() -> None:
    keys = [f'"k{i}": 1' for i in range(jsonkeys._SCAN_TOKENS + 10)]
    text = ("{" + ", ".join(keys) + "}").encode()
    assert jsonkeys._scan(text) is None and jsonkeys.duplicate_key(text) is None
    text = ("{" + ", ".join([*keys, '"k7": 2']) + "}").encode()
    assert jsonkeys.duplicate_key(text) == "k7"
    assert jsonkeys.duplicate_key(json.dumps([{"a": i} for i in range(30_000)]).encode()) is None
