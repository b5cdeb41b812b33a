"""`check_database_url`: the URLs scourwatch works with, and a message for every other one that
says what is wrong without repeating a password."""

from __future__ import annotations

import pytest

from storage.db import UnsupportedDatabaseError, check_database_url


@pytest.mark.parametrize(
    "url",
    [
        "sqlite:///scourwatch.db",
        "sqlite:////var/lib/scourwatch/scourwatch.db",
        "postgresql+psycopg://user:s3cret@127.0.0.1:5432/scour",
        "postgresql+psycopg://user@[::1]:5432/scour",
        "postgresql://user@db/scour",
    ],
)
def test_the_supported_urls_pass(url: str) -> None:
    check_database_url(url)


@pytest.mark.parametrize(
    "url",
    [
        # make_url raised ValueError (int() of the port), which no command caught
        "postgresql+psycopg://user:s3cret@h:notaport/x",
        "postgresql+psycopg://user:s3cret@[::1/x",
        "postgresql+psycopg://user:s3cret@h:/x",
    ],
)
def test_an_unreadable_host_or_port_is_a_malformed_url(url: str) -> None:
    with pytest.raises(UnsupportedDatabaseError) as caught:
        check_database_url(url)
    message = str(caught.value)
    assert message.startswith("malformed database URL: its host or port cannot be read")
    assert "sqlite:///PATH" in message and "postgresql+psycopg://" in message
    assert "s3cret" not in message and "user" not in message


@pytest.mark.parametrize("port", ["0", "65536", "99999"])
def test_a_port_out_of_range_is_a_malformed_url(port: str) -> None:
    with pytest.raises(UnsupportedDatabaseError, match=f"port {port} is not in 1-65535") as caught:
        check_database_url(f"postgresql+psycopg://user:s3cret@h:{port}/x")
    assert "s3cret" not in str(caught.value)


def test_an_unparsable_url_is_malformed_without_echoing_it() -> None:
    with pytest.raises(UnsupportedDatabaseError, match=r"^malformed database URL; use ") as caught:
        check_database_url("user:s3cret@host")
    assert "s3cret" not in str(caught.value)


@pytest.mark.parametrize(
    "url",
    [
        "sqlite://",
        "sqlite:///",
        "sqlite:///:memory:",
        "sqlite:///file:x?mode=memory&uri=true",
    ],
)
def test_in_memory_sqlite_is_refused_asking_for_a_file(url: str) -> None:
    """`db upgrade --db sqlite://` printed "at revision None" and exited 0, keeping nothing."""
    with pytest.raises(UnsupportedDatabaseError) as caught:
        check_database_url(url)
    message = str(caught.value)
    assert "in-memory SQLite" in message and "sqlite:///PATH" in message
    assert "path" in message


def test_other_schemes_are_still_named() -> None:
    with pytest.raises(UnsupportedDatabaseError, match="scheme 'mysql' is not supported"):
        check_database_url("mysql://u@h/d")


@pytest.mark.parametrize("query", ["timeout=abc", "detect_types=x", "check_same_thread=maybe"])
def test_an_sqlite_url_with_query_arguments_is_refused_naming_them(query: str) -> None:
    """`db current --db 'sqlite:///x.db?timeout=abc'` (and serve) ended in a traceback."""
    with pytest.raises(UnsupportedDatabaseError) as caught:
        check_database_url(f"sqlite:////tmp/x.db?{query}")
    assert "takes no query arguments" in str(caught.value)
    assert query.split("=")[0] in str(caught.value)
