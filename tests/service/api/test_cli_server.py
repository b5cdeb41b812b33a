"""The operator commands: db, token, and serve's refusals (out-of-date schema, open host)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from storage import migrate

EXE = str(Path(sys.executable).parent / "scourwatch")


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [EXE, *args], capture_output=True, text=True, timeout=timeout, check=False
    )


def test_serve_refuses_an_out_of_date_schema(database_url: str) -> None:
    proc = _run("serve", "--db", database_url, "--port", "1")
    assert proc.returncode == 2
    assert "scourwatch db upgrade" in proc.stderr and "Traceback" not in proc.stderr


def test_db_upgrade_current_check_and_tokens(database_url: str) -> None:
    # an SQLite file that does not exist yet is not created by a look (exit 2), an empty
    # PostgreSQL database is out of date (exit 1)
    assert _run("db", "current", "--db", database_url).returncode == (
        2 if database_url.startswith("sqlite") else 1
    )
    up = _run("db", "upgrade", "--db", database_url)
    assert up.returncode == 0 and f"at revision {migrate.head_revision()}" in up.stdout
    assert "ok" in _run("db", "current", "--db", database_url).stdout
    # no token yet: only loopback
    refused = _run("serve", "--db", database_url, "--host", "0.0.0.0", "--port", "1")
    assert refused.returncode == 2 and "loopback" in refused.stderr
    bad = _run("token", "create", "--role", "root", "--db", database_url)
    assert bad.returncode == 2 and "--role" in bad.stderr
    token = _run("token", "create", "--role", "read", "--db", database_url).stdout.strip()
    assert token.startswith("sw_") and len(token) > 40
    listed = _run("token", "list", "--db", database_url).stdout
    assert "read" in listed and token not in listed
    check = _run("db", "check", "--db", database_url)
    assert check.returncode == 0
    assert _run("token", "revoke", "1", "--db", database_url).returncode == 0
    assert "revoked" in _run("token", "list", "--db", database_url).stdout


def test_replay_says_what_is_wrong(tmp_path: Path) -> None:
    proc = _run("replay", str(tmp_path / "missing"), "--url", "http://127.0.0.1:9")
    assert proc.returncode == 2 and "dataset directory" in proc.stderr
