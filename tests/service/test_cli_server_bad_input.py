"""Bad input to the server-side commands stops them with a message that says what to fix,
exit code 2, no traceback and nothing stored changed: malformed and in-memory database URLs,
an SQLite path that cannot be created, token ids no database holds, a service that cannot be
reached (said at once, not after the whole retry window), a bridge id the service would never
accept, and an upgrade to a revision the database is already past."""

from __future__ import annotations

import http.server
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from click.testing import Result
from http_support import serve_handler
from typer.testing import CliRunner

from service.cli import app as cli_app
from service.cli_server import ReplayError, replay
from storage import migrate

EXE = str(Path(sys.executable).parent / "scourwatch")


def _invoke(*args: str) -> Result:
    return CliRunner().invoke(cli_app, list(args))


def _refused(*args: str) -> str:
    """Run a command in this process; it must stop with exit 2 and no exception."""
    result = _invoke(*args)
    assert result.exit_code == 2, (result.output, result.exception)
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(
        result.exception
    )
    assert "Traceback" not in result.output
    return result.stderr


DB_COMMANDS = [
    ("db", "current"),
    ("db", "upgrade"),
    ("db", "check"),
    ("db", "downgrade", "base"),
    ("token", "list"),
    ("token", "revoke", "1"),
    ("token", "create", "--role", "read"),
    ("serve",),
]

MALFORMED = [
    "postgresql+psycopg://nobody:s3cret@h:notaport/x",
    "postgresql+psycopg://nobody:s3cret@[::1/x",
]


# --- 1. a malformed database URL -----------------------------------------------------------


@pytest.mark.parametrize("url", MALFORMED)
@pytest.mark.parametrize("command", DB_COMMANDS)
def test_a_malformed_database_url_is_named(command: tuple[str, ...], url: str) -> None:
    """It crashed every database command with `ValueError: invalid literal for int()`."""
    err = _refused(*command, "--db", url)
    assert err.startswith("error: malformed database URL"), err
    assert "sqlite:///PATH" in err and "postgresql+psycopg://" in err
    assert "s3cret" not in err


@pytest.mark.parametrize("command", [("token", "list"), ("db", "current"), ("serve",)])
def test_a_malformed_scourwatch_database_url_is_named(
    monkeypatch: pytest.MonkeyPatch, command: tuple[str, ...]
) -> None:
    monkeypatch.setenv("SCOURWATCH_DATABASE_URL", MALFORMED[0])
    err = _refused(*command)
    assert err.startswith("error: malformed database URL") and "s3cret" not in err


def test_the_installed_command_says_so_without_a_traceback() -> None:
    proc = subprocess.run(
        [EXE, "db", "current", "--db", MALFORMED[0]],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("error: malformed database URL"), proc.stderr
    assert "Traceback" not in proc.stderr and "ValueError" not in proc.stderr


# --- 2. in-memory SQLite --------------------------------------------------------------------


@pytest.mark.parametrize("url", ["sqlite://", "sqlite:///", "sqlite:///:memory:"])
@pytest.mark.parametrize(
    "command",
    [("db", "upgrade"), ("serve", "--upgrade"), ("token", "create", "--role", "admin")],
)
def test_in_memory_sqlite_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, command: tuple[str, ...], url: str
) -> None:
    """`db upgrade --db sqlite://` said "at revision None" and exited 0, keeping nothing;
    `serve --upgrade` then failed on "no such table: api_tokens"."""
    monkeypatch.chdir(tmp_path)
    err = _refused(*command, "--db", url)
    assert "in-memory SQLite" in err and "sqlite:///PATH" in err, err
    assert list(tmp_path.iterdir()) == []  # no ":memory:" file either


# --- 3. an SQLite path that cannot be created ----------------------------------------------


@pytest.fixture
def a_file(tmp_path: Path) -> Path:
    path = tmp_path / "afile"
    path.write_text("not a directory\n")
    return path


def _unchanged(a_file: Path) -> None:
    assert a_file.is_file() and a_file.read_text() == "not a directory\n"


@pytest.mark.parametrize("command", [("db", "upgrade"), ("serve", "--upgrade")])
@pytest.mark.parametrize("below", ["x.db", "sub/x.db"])
def test_an_sqlite_file_under_a_regular_file_is_named(
    a_file: Path, command: tuple[str, ...], below: str
) -> None:
    """FileExistsError traceback from the directory creation."""
    db = a_file / below
    err = _refused(*command, "--db", f"sqlite:///{db}")
    assert f"cannot create or open the SQLite database {db}: {a_file} is not a directory" in err
    _unchanged(a_file)


@pytest.mark.parametrize("command", [("db", "upgrade"), ("serve", "--upgrade")])
def test_a_data_dir_that_is_a_file_is_named(
    a_file: Path, monkeypatch: pytest.MonkeyPatch, command: tuple[str, ...]
) -> None:
    monkeypatch.delenv("SCOURWATCH_DATABASE_URL", raising=False)
    monkeypatch.setenv("SCOURWATCH_DATA_DIR", str(a_file))
    err = _refused(*command)
    assert f"{a_file} is not a directory" in err, err
    _unchanged(a_file)


def test_an_sqlite_path_that_is_a_directory_is_named(tmp_path: Path) -> None:
    err = _refused("db", "upgrade", "--db", f"sqlite:///{tmp_path}")
    assert f"{tmp_path} is a directory; give a file name" in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write to any directory")
def test_an_sqlite_file_in_a_directory_not_writable_is_named(tmp_path: Path) -> None:
    """PermissionError traceback from the directory creation."""
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        err = _refused("db", "upgrade", "--db", f"sqlite:///{locked / 'sub' / 'x.db'}")
        assert f"the directory {locked} is not writable" in err, err
        assert list(locked.iterdir()) == []
    finally:
        locked.chmod(0o700)


# --- 4. token ids no database holds ----------------------------------------------------------


@pytest.mark.parametrize("token_id", ["99999999999999999999999", str(2**63), "0", "-5"])
def test_revoking_a_token_id_no_database_holds_says_there_is_none(
    database_url: str, token_id: str
) -> None:
    """An id past 64 bits ended in an OverflowError traceback (SQLite)."""
    migrate.upgrade(database_url)
    created = _invoke("token", "create", "--role", "read", "--db", database_url)
    assert created.exit_code == 0, created.output
    err = _refused("token", "revoke", "--db", database_url, "--", token_id)
    assert err.strip() == f"error: no active token with id {token_id}", err
    # the largest id a database holds is looked up (and not found) like any other
    err = _refused("token", "revoke", "--db", database_url, str(2**63 - 1))
    assert err.strip() == f"error: no active token with id {2**63 - 1}", err
    listed = _invoke("token", "list", "--db", database_url)
    assert listed.stdout.startswith("1\tread\tactive\t"), listed.stdout


# --- 5. a service that cannot be reached -----------------------------------------------------


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from simulator.dataset import write_dataset
    from simulator.scenario import Scenario

    root = tmp_path_factory.mktemp("replay")
    sc = Scenario(model="quarter-car", n_events=2, seed=1, spans_m=(20.0, 20.0), baseline_events=1)
    write_dataset(sc, root / "data", root / "answer", workers=1)
    return root / "data"


def _free_port() -> int:
    """A port of 127.0.0.1 where nothing listens."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def test_replay_says_at_once_that_the_service_cannot_be_reached(dataset: Path) -> None:
    """It showed only an empty progress bar for the whole retry window (300 s by default)."""
    url = f"http://127.0.0.1:{_free_port()}"
    result = _invoke("replay", str(dataset), "--url", url, "--token", "T", "--retry-for", "1")
    assert result.exit_code == 2, result.output
    lines = [x for x in result.stderr.splitlines() if x.strip() and "replaying" not in x]
    assert lines[0] == (
        f"cannot reach {url} (connection refused); retrying for up to 1 s (--retry-for)"
    ), result.stderr
    assert result.stderr.count("cannot reach") == 1
    assert "still failing after 1 s (ConnectError)" in lines[-1]


def test_replay_quiet_says_only_the_error(dataset: Path) -> None:
    """--quiet: no bar, no summary, no notice (README); the error still goes to stderr."""
    url = f"http://127.0.0.1:{_free_port()}"
    result = _invoke(
        "replay", str(dataset), "--url", url, "--token", "T", "--retry-for", "0.5", "--quiet"
    )
    assert result.exit_code == 2, result.output
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: GET "), result.stderr
    assert "still failing after 0.5 s" in lines[0]


def test_the_notice_is_given_once_and_only_before_the_service_answers(dataset: Path) -> None:
    notices: list[str] = []
    url = f"http://127.0.0.1:{_free_port()}"
    with pytest.raises(ReplayError, match="still failing"):
        replay(dataset, url=url, token="T", retry_for_s=1.0, notice=notices.append)
    assert notices == [
        f"cannot reach {url} (connection refused); retrying for up to 1 s (--retry-for)"
    ]
    # no retry window, no "retrying"
    notices.clear()
    with pytest.raises(ReplayError, match="still failing after 0 s"):
        replay(dataset, url=url, token="T", retry_for_s=0.0, notice=notices.append)
    assert notices == []


@pytest.fixture
def unavailable_server() -> Iterator[str]:
    """A server that answers every request 503."""

    class Handler(http.server.BaseHTTPRequestHandler):
        def _answer(self) -> None:
            self.rfile.read(int(self.headers.get("Content-Length") or 0))
            self.send_response(503)
            self.send_header("Content-Length", "0")
            self.end_headers()

        do_GET = do_PUT = do_POST = _answer  # noqa: N815 (http.server names them so)

        def log_message(self, *args: object) -> None:
            pass

    with serve_handler(Handler) as url:
        yield url


def test_a_first_answer_of_5xx_is_said_too(dataset: Path, unavailable_server: str) -> None:
    notices: list[str] = []
    with pytest.raises(ReplayError, match=r"still failing after 0.5 s \(HTTP 503\)"):
        replay(dataset, url=unavailable_server, token="T", retry_for_s=0.5, notice=notices.append)
    assert notices == [
        f"{unavailable_server} answered HTTP 503; retrying for up to 0.5 s (--retry-for)"
    ]


# --- minor: --bridge-id, db upgrade --revision -----------------------------------------------


@pytest.mark.parametrize("bridge_id", ["../etc", "a/b", "-x", "", "b" * 65])
def test_replay_refuses_a_bridge_id_the_service_never_accepts(
    dataset: Path, bridge_id: str
) -> None:
    """`--bridge-id ../etc` ended as "HTTP 404" after contacting the service."""
    started = time.monotonic()
    err = _refused(
        "replay", str(dataset), "--url", f"http://127.0.0.1:{_free_port()}", "--token", "T",
        "--bridge-id", bridge_id, "--retry-for", "3",
    )  # fmt: skip
    assert err.startswith(f"error: --bridge-id {bridge_id!r} is not a bridge id"), err
    assert "cannot reach" not in err
    assert time.monotonic() - started < 3  # refused before any request


def test_db_upgrade_to_a_revision_already_past_says_so(database_url: str) -> None:
    """`db upgrade --revision 0001` on a database at a later revision did nothing, exit 0."""
    migrate.upgrade(database_url)
    head = migrate.head_revision()
    for revision in ("0001", "0002", "base"):
        err = _refused("db", "upgrade", "--revision", revision, "--db", database_url)
        assert f"is at revision {head}, already past {revision}: nothing was changed" in err
        assert f"scourwatch db downgrade {revision}" in err
        assert migrate.current_revision(database_url) == head
    # the upgrades that go forward, or stay, still work
    again = _invoke("db", "upgrade", "--revision", head, "--db", database_url)
    assert again.exit_code == 0, again.output


def test_db_upgrade_step_by_step_still_works(sqlite_url: str) -> None:
    for revision in migrate.known_revisions():
        result = _invoke("db", "upgrade", "--revision", revision, "--db", sqlite_url)
        assert result.exit_code == 0, result.output
        assert migrate.current_revision(sqlite_url) == revision


@pytest.mark.parametrize("revision", ["head+1", "heads+1", "0002+5", "base+4", "+1"])
def test_db_upgrade_beyond_the_newest_revision_says_so(sqlite_url: str, revision: str) -> None:
    """A step past the newest revision ended in a traceback (Alembic's AssertionError)."""
    migrate.upgrade(sqlite_url)
    err = _refused("db", "upgrade", "--revision", revision, "--db", sqlite_url)
    assert err.startswith(f"error: revision {revision!r} steps beyond the newest: "), err
    assert err.rstrip().endswith("the revisions are base, 0001, 0002, 0003"), err
    assert migrate.current_revision(sqlite_url) == "0003"


def test_relative_revisions_are_steps_along_the_line(sqlite_url: str) -> None:
    """`head-1` on a database at the head did nothing with exit 0; now it is the refusal of an
    upgrade backwards. `+1` and `-1` step from the database's revision, `0001+1` from 0001;
    a downgrade that would go forward is refused as well."""
    migrate.upgrade(sqlite_url)
    err = _refused("db", "upgrade", "--revision", "head-1", "--db", sqlite_url)
    assert "is at revision 0003, already past 0002: nothing was changed" in err, err
    ok = _invoke("db", "downgrade", "--db", sqlite_url, "--", "-1")  # '--': not an option
    assert ok.exit_code == 0 and migrate.current_revision(sqlite_url) == "0002", ok.output
    err = _refused("db", "downgrade", "head", "--db", sqlite_url)
    assert "is at revision 0002, before 0003: nothing was changed" in err, err
    assert "db downgrade never goes forward" in err
    for start, revision, expected in (
        ("0002", "+1", "0003"),
        ("0001", "0001+1", "0002"),
        ("0001", "head-1", "0002"),
        ("base", "+2", "0002"),
    ):
        migrate.downgrade(sqlite_url, start)
        result = _invoke("db", "upgrade", "--revision", revision, "--db", sqlite_url)
        assert result.exit_code == 0, result.output
        assert migrate.current_revision(sqlite_url) == expected, (start, revision)
