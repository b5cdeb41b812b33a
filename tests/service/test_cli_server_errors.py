"""The operator commands stop with a message that says what to fix, never a traceback: bad or
unreachable database URLs, unknown revisions, an out-of-date schema, a bad port, a service URL
that can never work."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from click.testing import Result
from http_support import serve_handler
from typer.testing import CliRunner

from service.cli import app as cli_app
from service.cli_server import ReplayError, ReplayStats, _request
from storage import migrate

EXE = str(Path(sys.executable).parent / "scourwatch")
UNREACHABLE = "postgresql+psycopg://nobody:s3cret@127.0.0.1:1/x"


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [EXE, *args], capture_output=True, text=True, timeout=timeout, check=False
    )


def _refused_in_process(*args: str) -> str:
    """A command run in this process (no interpreter start-up) that must stop with exit 2."""
    result = CliRunner().invoke(cli_app, list(args))
    assert result.exit_code == 2, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return result.stderr


def _refused(proc: subprocess.CompletedProcess[str], *, code: int = 2) -> str:
    assert proc.returncode == code, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    for exception in ("NoSuchModuleError", "OperationalError", "CommandError", "OverflowError"):
        assert exception not in proc.stderr
    return proc.stderr


@pytest.mark.parametrize(
    "command",
    [("serve",), ("db", "current"), ("db", "check"), ("db", "upgrade"), ("token", "list")],
)
def test_an_unsupported_database_url_names_the_supported_ones(command: tuple[str, ...]) -> None:
    err = _refused(_run(*command, "--db", "bogus://x"))
    assert "scheme 'bogus' is not supported" in err
    assert "sqlite:///" in err and "postgresql+psycopg://" in err


@pytest.mark.parametrize(
    "command",
    [("serve",), ("db", "current"), ("db", "upgrade"), ("token", "create", "--role", "read")],
)
def test_an_unreachable_database_is_named_with_the_password_masked(
    command: tuple[str, ...],
) -> None:
    err = _refused(_run(*command, "--db", UNREACHABLE))
    assert "could not reach the database postgresql+psycopg://nobody:***@127.0.0.1:1/x" in err
    assert "s3cret" not in err
    assert "Connection refused" in err or "failed" in err  # the driver's one-line reason
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("port", ["-1", "0", "65536"])
def test_serve_refuses_a_port_out_of_range(sqlite_url: str, port: str) -> None:
    migrate.upgrade(sqlite_url)  # so that only the port can stop it
    err = _refused(_run("serve", "--db", sqlite_url, "--port", port, timeout=30))
    assert "--port" in err


def test_serve_on_a_port_in_use_names_it_before_serving(sqlite_url: str) -> None:
    """It used to print "serving … on http://127.0.0.1:PORT", then uvicorn's [Errno 98] log
    line, and exit 3."""
    migrate.upgrade(sqlite_url)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = _run("serve", "--db", sqlite_url, "--port", str(port), timeout=60)
    err = _refused(proc)
    assert err.strip().splitlines() == [
        f"error: 127.0.0.1:{port} is already in use (another `scourwatch serve`?); stop what "
        "listens there or pick another --port"
    ]
    assert "serving" not in proc.stdout and "Errno" not in err


@pytest.mark.parametrize(
    "command",
    [
        ("serve",),
        ("db", "current"),
        ("db", "check"),
        ("db", "downgrade", "base"),
        ("token", "list"),
        ("token", "revoke", "1"),
        ("token", "create", "--role", "read"),
    ],
)
def test_a_missing_sqlite_file_is_named_and_not_created(
    tmp_path: Path, command: tuple[str, ...]
) -> None:
    missing = tmp_path / "typo" / "scourwatch.db"
    url = f"sqlite:///{missing}"
    err = _refused_in_process(*command, "--db", url)
    assert f"no SQLite database at {missing}" in err, err
    assert f"scourwatch db upgrade --db {url}" in err
    assert not missing.exists() and not missing.parent.exists()


@pytest.mark.parametrize("content", [b"", b"Q", b"not a database " * 20])
@pytest.mark.parametrize(
    "command",
    [
        ("serve",),
        ("db", "current"),
        ("db", "check"),
        ("token", "list"),
        ("token", "create", "--role", "read"),
    ],
)
def test_a_file_too_short_for_a_database_is_named_and_left_as_it_is(
    tmp_path: Path, command: tuple[str, ...], content: bytes
) -> None:
    """SQLite takes a file shorter than its header for an empty database and writes one over
    it: `token list`, `db current` and `db check` had turned a 1-byte file into 4 KiB."""
    path = tmp_path / "scourwatch.db"
    path.write_bytes(content)
    err = _refused_in_process(*command, "--db", f"sqlite:///{path}")
    assert str(path) in err and ("empty file" in err if not content else "bytes" in err), err
    assert path.read_bytes() == content
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scourwatch.db"]  # no -wal, -shm


def test_serve_follows_scourwatch_auto_upgrade(tmp_path: Path) -> None:
    """SCOURWATCH_AUTO_UPGRADE=true (documented for serve) creates and migrates the database;
    with no token, a non-loopback address is then refused, before anything listens."""
    db = tmp_path / "new" / "scourwatch.db"
    env = {**os.environ, "SCOURWATCH_AUTO_UPGRADE": "true"}
    proc = subprocess.run(
        [EXE, "serve", "--db", f"sqlite:///{db}", "--host", "0.0.0.0", "--port", "1"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        env=env,
    )
    err = _refused(proc)
    assert "only listens on loopback" in err, err
    assert migrate.current_revision(f"sqlite:///{db}") == migrate.head_revision()
    # --no-upgrade overrides the variable
    other = tmp_path / "other.db"
    proc = subprocess.run(
        [EXE, "serve", "--no-upgrade", "--db", f"sqlite:///{other}", "--port", "1"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        env=env,
    )
    assert "no SQLite database at" in _refused(proc) and not other.exists()


def test_unknown_revisions_are_named_with_the_known_ones(database_url: str) -> None:
    known = ", ".join(migrate.known_revisions())
    assert known.startswith("0001, 0002")
    migrate.upgrade(database_url)  # downgrade needs a database (upgrade no longer makes one)
    for args in (("db", "upgrade", "--revision", "9999"), ("db", "downgrade", "9999")):
        err = _refused(_run(*args, "--db", database_url))
        assert f"unknown revision '9999'; the known revisions are {known}" in err


def test_a_downgrade_that_would_delete_data_is_refused_until_told(database_url: str) -> None:
    """`db downgrade base` dropped every table and exited 0 (the bug hunt's case): with data
    it now stops with exit 2, says what would go and how to go ahead, and changes nothing."""
    migrate.upgrade(database_url)
    assert _run("token", "create", "--role", "read", "--db", database_url).returncode == 0
    err = _refused_in_process("db", "downgrade", "base", "--db", database_url)
    assert "db downgrade base would delete every table, with 1 API tokens" in err, err
    assert "Nothing was changed" in err and "--discard-data" in err
    assert migrate.current_revision(database_url) == migrate.head_revision()
    result = CliRunner().invoke(
        cli_app, ["db", "downgrade", "base", "--discard-data", "--db", database_url]
    )
    assert result.exit_code == 0, result.output
    assert migrate.current_revision(database_url) is None


def test_an_unknown_revision_creates_no_sqlite_file(tmp_path: Path) -> None:
    """The refused upgrade left an empty file behind, which later commands then took for a
    database at revision none instead of saying there is none at that path."""
    target = tmp_path / "sub" / "new.db"
    err = _refused(_run("db", "upgrade", "--revision", "9999", "--db", f"sqlite:///{target}"))
    assert "unknown revision '9999'" in err
    assert not target.exists()
    err = _refused(_run("db", "current", "--db", f"sqlite:///{target}"))
    assert "no SQLite database" in err, err
    assert (
        _run("db", "upgrade", "--revision", "0001", "--db", f"sqlite:///{target}").returncode == 0
    )
    assert target.exists()


def test_db_check_on_an_older_schema_says_to_upgrade(database_url: str) -> None:
    assert _run("db", "upgrade", "--revision", "0001", "--db", database_url).returncode == 0
    err = _refused(_run("db", "check", "--db", database_url), code=1)
    assert "the schema is at revision 0001" in err and "scourwatch db upgrade" in err
    assert "no such column" not in err and "does not exist" not in err
    assert _run("db", "upgrade", "--db", database_url).returncode == 0
    assert _run("db", "check", "--db", database_url).returncode == 0


@pytest.mark.parametrize("url", ["ftp://127.0.0.1/", "http://"])
def test_a_request_that_can_never_succeed_is_not_retried(url: str) -> None:
    stats = ReplayStats()
    started = time.monotonic()
    with httpx.Client() as client, pytest.raises(ReplayError, match="not retried"):
        _request(client, "GET", url, retry_for_s=5.0, stats=stats, lock=threading.Lock())
    assert stats.retries == 0 and time.monotonic() - started < 2.0


def test_a_connect_error_is_still_retried() -> None:
    stats = ReplayStats()
    with httpx.Client() as client, pytest.raises(ReplayError, match="still failing"):
        _request(
            client,
            "GET",
            "http://127.0.0.1:9/",
            retry_for_s=0.5,
            stats=stats,
            lock=threading.Lock(),
        )
    assert stats.retries >= 1


@pytest.mark.parametrize(
    ("url", "reason"),
    [
        ("notaurl", "must start with http:// or https://"),
        ("http://:80", "has no host"),
        # these reached the dashboard at / (HTML) and ended in a traceback, or a late 404
        ("http://127.0.0.1:9?x=1", "must be the service's root"),
        ("http://127.0.0.1:9/#x", "must be the service's root"),
        ("http://127.0.0.1:9/v1", "must be the service's root"),
    ],
)
def test_replay_refuses_a_url_that_can_never_work_at_once(
    tmp_path: Path, url: str, reason: str
) -> None:
    from simulator.dataset import write_dataset
    from simulator.scenario import Scenario

    sc = Scenario(model="quarter-car", n_events=2, seed=1, spans_m=(20.0, 20.0), baseline_events=1)
    write_dataset(sc, tmp_path / "data", tmp_path / "answer", workers=1)
    started = time.monotonic()
    err = _refused(_run("replay", str(tmp_path / "data"), "--url", url, "--token", "x", timeout=60))
    assert f"--url {url!r} {reason}" in err
    assert time.monotonic() - started < 30  # not --retry-for's 300 s


def test_token_create_from_env_checks_the_token(
    sqlite_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    migrate.upgrade(sqlite_url)
    good = "a" * 20 + "B" * 20

    def create(role: str, value: str | None) -> Result:
        if value is None:
            monkeypatch.delenv("SW_TOKEN", raising=False)
        else:
            monkeypatch.setenv("SW_TOKEN", value)
        args = ("token", "create", "--role", role, "--from-env", "SW_TOKEN", "--db", sqlite_url)
        return CliRunner().invoke(cli_app, list(args))

    def refused(result: Result) -> str:
        assert result.exit_code == 2, result.output
        assert result.exception is None or isinstance(result.exception, SystemExit)
        return result.stderr

    assert "SW_TOKEN is not set" in refused(create("ingest", None))
    assert "at least 32 characters" in refused(create("ingest", "short"))
    assert "at least 32 characters" in refused(create("ingest", "x" * 20 + " " + "y" * 20))
    first = create("ingest", good)
    assert first.exit_code == 0 and "stored the token of SW_TOKEN as id 1" in first.stdout
    assert good not in first.output
    again = create("ingest", good)
    assert again.exit_code == 0 and "already stored as id 1 (role ingest)" in again.stdout
    assert "already stored with role ingest" in refused(create("admin", good))
    revoked = CliRunner().invoke(cli_app, ["token", "revoke", "1", "--db", sqlite_url])
    assert revoked.exit_code == 0, revoked.output
    assert "was revoked" in refused(create("ingest", good))
    listed = CliRunner().invoke(cli_app, ["token", "list", "--db", sqlite_url]).stdout
    assert listed.count("\n") == 1 and "revoked" in listed


@pytest.fixture
def html_server() -> Iterator[str]:
    """Another web server at the address: every answer is an HTML page."""
    import http.server

    class Handler(http.server.BaseHTTPRequestHandler):
        def _page(self) -> None:
            length = int(self.headers.get("Content-Length") or 0)
            self.rfile.read(length)
            body = b"<html><body>not the service</body></html>"
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        do_GET = do_PUT = do_POST = _page  # noqa: N815 (http.server names them so)

        def log_message(self, *args: object) -> None:
            pass

    with serve_handler(Handler) as url:
        yield url


def test_replay_and_report_say_when_the_answer_is_not_json(
    tmp_path: Path, html_server: str
) -> None:
    """A server that answers HTML (not the service) is named as such, with no traceback."""
    from simulator.dataset import write_dataset
    from simulator.scenario import Scenario

    sc = Scenario(model="quarter-car", n_events=2, seed=1, spans_m=(20.0, 20.0), baseline_events=1)
    write_dataset(sc, tmp_path / "data", tmp_path / "answer", workers=1)
    err = _refused(
        _run("replay", str(tmp_path / "data"), "--url", html_server, "--token", "x", timeout=60)
    )
    assert "not JSON (is --url the scourwatch service?)" in err and "Traceback" not in err
    out = tmp_path / "r.html"
    err = _refused(
        _run("report", "--url", html_server, "--bridge", "b1", "--token", "x", str(out), timeout=60)
    )
    assert "not JSON (is --url the scourwatch service?)" in err and "Traceback" not in err
    assert not out.exists()
    err = _refused(
        _run("report", "--url", html_server + "/v1", "--bridge", "b1", str(out), timeout=60)
    )
    assert "must be the service's root" in err
    err = _refused(
        _run(
            "report",
            "--url",
            html_server,
            "--bridge",
            "b1",
            "--batch-sizes",
            "7",
            str(out),
            timeout=60,
        )
    )
    assert "--batch-sizes is for a dataset only" in err


@pytest.mark.parametrize("value", ["-1", "nan"])
def test_replay_refuses_a_negative_retry_time(tmp_path: Path, value: str) -> None:
    result = CliRunner().invoke(
        cli_app, ["replay", str(tmp_path), "--retry-for", value, "--token", "x"]
    )
    assert result.exit_code == 2, result.output
    assert "--retry-for" in result.output


@pytest.mark.parametrize(
    ("variable", "value", "command"),
    [
        ("SCOURWATCH_MAX_BULK_EVENTS", "abc", ("db", "current")),
        ("SCOURWATCH_GAP_TIMEOUT_S", "-1", ("token", "list")),
        ("SCOURWATCH_MAX_SPEED_M_S", "inf", ("db", "upgrade")),
        ("SCOURWATCH_LOG_FORMAT", "xml", ("serve", "--port", "18999")),
        ("SCOURWATCH_AUTO_UPGRADE", "perhaps", ("serve", "--port", "18999")),
        # accepted before, and then every processing pass failed with a bare OverflowError
        ("SCOURWATCH_LEASE_S", "1e12", ("serve", "--port", "18999")),
        ("SCOURWATCH_PROCESS_CHUNK_EVENTS", str(2**63), ("serve", "--port", "18999")),
    ],
)
def test_a_bad_environment_variable_is_named_not_a_traceback(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    variable: str,
    value: str,
    command: tuple[str, ...],
) -> None:
    """A bad SCOURWATCH_* value stopped every command with pydantic's traceback (exit 1);
    infinity was taken as a speed limit."""
    monkeypatch.setenv(variable, value)
    stderr = _refused_in_process(*command, "--db", f"sqlite:///{tmp_path / 'x.db'}")
    assert stderr.startswith(f"error: environment variable {variable}='{value}': "), stderr
    assert "unset it for the default" in stderr
    assert not (tmp_path / "x.db").exists()  # stopped before touching the database


def test_a_password_given_as_a_query_parameter_is_masked() -> None:
    """libpq also reads ``?password=`` and ``?sslpassword=``: they were printed in clear."""
    err = _refused_in_process(
        "db", "current", "--db",
        "postgresql+psycopg://nobody@127.0.0.1:1/x?password=s3cret&sslpassword=t0p&connect_timeout=3",
    )  # fmt: skip
    assert "s3cret" not in err and "t0p" not in err, err
    assert "password=***" in err and "sslpassword=***" in err and "connect_timeout=3" in err


def test_token_create_refuses_a_name_or_token_the_database_cannot_hold(
    database_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A name of 300 characters was stored by SQLite and refused by PostgreSQL (varchar 200);
    a name or a supplied token of bytes that are not UTF-8 ended in UnicodeEncodeError. Each
    is now refused on both, before anything is stored; 200 characters are stored."""
    migrate.upgrade(database_url)
    monkeypatch.setenv("SW_TOKEN", "a" * 36 + "\udcff")  # the byte 0xff in the environment
    for extra, message in (
        (["--name", "x" * 300], "error: --name has 300 characters; at most 200 are stored"),
        (["--name", "bad\udcfe"], "error: --name is not valid UTF-8 text"),
        (["--from-env", "SW_TOKEN"], "error: --from-env SW_TOKEN: the token is not valid UTF-8"),
    ):
        err = _refused_in_process("token", "create", "--role", "read", *extra, "--db", database_url)
        assert err.startswith(message), err
    listed = CliRunner().invoke(cli_app, ["token", "list", "--db", database_url])
    assert listed.exit_code == 0 and listed.stdout.strip() == "", listed.output
    ok = CliRunner().invoke(
        cli_app, ["token", "create", "--role", "read", "--name", "y" * 200, "--db", database_url]
    )
    assert ok.exit_code == 0, ok.output
    assert "y" * 200 in CliRunner().invoke(cli_app, ["token", "list", "--db", database_url]).stdout


def test_serve_warns_when_every_token_is_revoked(tmp_path: Path) -> None:
    """The service stays closed once every token is revoked (it had opened to every local
    client as admin), and serve says why nothing can authenticate; with tokens ever created it
    may bind beyond loopback."""
    url = f"sqlite:///{tmp_path / 'scourwatch.db'}"
    migrate.upgrade(url)
    created = CliRunner().invoke(cli_app, ["token", "create", "--role", "admin", "--db", url])
    assert created.exit_code == 0, created.output
    revoked = CliRunner().invoke(cli_app, ["token", "revoke", "1", "--db", url])
    assert revoked.exit_code == 0, revoked.output
    with socket.socket() as taken:  # so that serve stops at its address check, after the warning
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = subprocess.run(
            [EXE, "serve", "--db", url, "--host", "0.0.0.0", "--port", str(port)],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
    assert "every token is revoked" in proc.stderr, proc.stderr
    assert "only listens on loopback" not in proc.stderr


def test_https_to_a_plain_http_service_is_not_retried() -> None:
    """replay --url https://… of a plain-HTTP service had been retried for --retry-for."""
    from http.server import BaseHTTPRequestHandler

    stats = ReplayStats()
    started = time.monotonic()
    with serve_handler(BaseHTTPRequestHandler) as url:
        with httpx.Client() as client, pytest.raises(ReplayError, match="TLS failed") as err:
            _request(
                client,
                "GET",
                url.replace("http://", "https://") + "/healthz",
                retry_for_s=30.0,
                stats=stats,
                lock=threading.Lock(),
            )
    assert "not retried" in str(err.value)
    assert stats.retries == 0 and time.monotonic() - started < 5.0


def test_a_lowest_speed_above_the_highest_is_refused_at_start(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SCOURWATCH_MIN_SPEED_M_S=200 had been accepted: the service started and refused every
    event (422 speed_m_s)."""
    monkeypatch.setenv("SCOURWATCH_MIN_SPEED_M_S", "200")
    stderr = _refused_in_process(
        "serve", "--port", "18999", "--db", f"sqlite:///{tmp_path / 'x.db'}"
    )
    assert "SCOURWATCH_MAX_SPEED_M_S" in stderr and "SCOURWATCH_MIN_SPEED_M_S = 200 m/s" in stderr
    assert not (tmp_path / "x.db").exists()


def _damaged_copy(tmp_path: Path) -> Path:
    """An upgraded SQLite database with its second page overwritten."""
    target = tmp_path / "damaged.db"
    migrate.upgrade(f"sqlite:///{target}")
    with target.open("r+b") as f:
        f.seek(4096 + 8)
        f.write(b"\xff" * 64)
    return target


def test_db_check_reports_a_damaged_sqlite_file_as_a_failed_check(tmp_path: Path) -> None:
    """It had said "could not reach the database … malformed" (exit 2), never running the
    integrity check it exists for."""
    target = _damaged_copy(tmp_path)
    proc = _run("db", "check", "--db", f"sqlite:///{target}")
    err = _refused(proc, code=1)
    assert proc.stdout.startswith("integrity_check: "), proc.stdout
    assert "integrity_check: ok" not in proc.stdout
    assert "could not reach" not in err and "restore it from a backup" in err, err


def test_db_check_does_not_wait_for_the_writers_lock(tmp_path: Path) -> None:
    """`db check` ran the integrity check in a BEGIN IMMEDIATE transaction: it waited for any
    writer (up to the 60 s busy timeout) and blocked ingest while it ran."""
    import sqlite3

    target = tmp_path / "busy.db"
    migrate.upgrade(f"sqlite:///{target}")
    writer = sqlite3.connect(target, isolation_level=None)
    try:
        writer.execute("BEGIN IMMEDIATE")  # a writer in the middle of its transaction
        proc = _run("db", "check", "--db", f"sqlite:///{target}", timeout=20)
    finally:
        writer.rollback()
        writer.close()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "integrity_check: ok" in proc.stdout


@contextlib.contextmanager
def _read_only(path: Path) -> Iterator[None]:
    """``path`` made unwritable for this process (root ignores modes: chattr +i then)."""
    if os.geteuid() != 0:
        mode = path.stat().st_mode
        path.chmod(0o555 if path.is_dir() else 0o444)
        try:
            yield
        finally:
            path.chmod(mode)
        return
    if subprocess.run(["chattr", "+i", str(path)], capture_output=True).returncode != 0:
        pytest.skip("chattr +i is not available here (root ignores file modes)")
    try:
        yield
    finally:
        subprocess.run(["chattr", "-i", str(path)], check=True)


def test_serve_refuses_an_sqlite_file_it_cannot_write(tmp_path: Path) -> None:
    """It had started and answered /readyz ok; every PUT and event was then a 503 that clients
    retried for ever."""
    target = tmp_path / "ro.db"
    migrate.upgrade(f"sqlite:///{target}")
    with _read_only(target):  # a process, so that a server started by mistake is stopped
        stderr = _refused(
            _run("serve", "--port", "18999", "--db", f"sqlite:///{target}", timeout=30)
        )
    assert f"cannot write the SQLite database {target}" in stderr, stderr
    assert "not writable" in stderr


def test_a_database_in_an_unwritable_directory_says_so(tmp_path: Path) -> None:
    """`db current` had said only "could not reach the database … unable to open database
    file"."""
    folder = tmp_path / "ro"
    folder.mkdir()
    target = folder / "x.db"
    migrate.upgrade(f"sqlite:///{target}")
    for extra in ("-wal", "-shm"):
        Path(f"{target}{extra}").unlink(missing_ok=True)
    with _read_only(folder):
        stderr = _refused_in_process("db", "current", "--db", f"sqlite:///{target}")
    assert f"the directory {folder} is not writable" in stderr, stderr
    assert "-wal and -shm" in stderr


def test_a_postgresql_server_that_never_answers_fails_within_the_connect_timeout() -> None:
    """A server that accepts connections and never answers had held `db current` for 133 s
    before its "connection timeout expired"."""
    from storage.db import CONNECT_TIMEOUT_S

    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(8)
        port = listener.getsockname()[1]
        started = time.monotonic()
        proc = _run(
            "db", "current", "--db", f"postgresql+psycopg://u@127.0.0.1:{port}/x", timeout=60
        )
        took_s = time.monotonic() - started
    err = _refused(proc)
    assert "could not reach the database" in err and "timeout" in err, err
    assert took_s < CONNECT_TIMEOUT_S * 2 + 10, took_s


def test_serve_refuses_an_empty_host() -> None:
    """--host '' had listened on every interface, printed as http://:PORT."""
    stderr = _refused_in_process("serve", "--host", "", "--port", "18999")
    assert "--host is empty" in stderr


def test_serve_refuses_more_workers_than_the_host_can_run() -> None:
    """--workers had no upper bound: 100000 spawned processes until the host was at a load of
    320, and SIGTERM could not stop it."""
    from service.cli_server import MAX_WORKERS_PER_CORE

    too_many = MAX_WORKERS_PER_CORE * (os.cpu_count() or 1) + 1
    stderr = _refused_in_process("serve", "--workers", str(too_many), "--port", "18999")
    assert f"--workers {too_many}" in stderr and "at most" in stderr, stderr


def test_token_create_refuses_a_name_with_control_characters(tmp_path: Path) -> None:
    db = f"sqlite:///{tmp_path / 'scourwatch.db'}"
    assert subprocess.run([EXE, "db", "upgrade", "--db", db], capture_output=True).returncode == 0
    stderr = _refused_in_process(
        "token", "create", "--role", "read", "--name", "a\x01b", "--db", db
    )
    assert "--name holds a control character" in stderr, stderr


@pytest.mark.parametrize("given", ["", " "])
def test_an_empty_revision_is_refused_not_taken_for_the_current_one(
    tmp_path: Path, given: str
) -> None:
    """``db upgrade --revision ""`` (an unset variable) and ``db downgrade ""`` had been taken
    for the database's own revision: nothing done, exit 0, as if it had been upgraded."""
    url = f"sqlite:///{tmp_path / 'old.db'}"
    migrate.upgrade(url, "0001")
    err = _refused_in_process("db", "upgrade", "--revision", given, "--db", url)
    assert "--revision is empty; give one of 0001, 0002" in err, err
    err = _refused_in_process("db", "downgrade", given, "--db", url)
    assert "the revision is empty; give one of 0001, 0002" in err, err
    assert migrate.current_revision(url) == "0001"  # nothing changed
    with pytest.raises(ValueError, match="the revision is empty"):
        migrate.absolute_revision(given, "0001")
    assert not migrate.is_known_revision(given)
