"""``docker/compose.yaml`` and ``docker/Dockerfile`` run commands of this package: run those same
commands outside Docker (no Docker engine here), so a stack that cannot start is a failing test.

The only changes made to the compose commands are the ones the sandbox needs, and each is
checked to apply: the database URL (the test's PostgreSQL database instead of the ``postgres``
service), the address (127.0.0.1 and a free port instead of 0.0.0.0:8000), the service's URL
for the simulator, and, for the simulator, a short dataset (options appended to its preset).
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
import zipfile
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _compose() -> dict[str, Any]:
    data: dict[str, Any] = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    return data


def _interpolate(text: str, env: dict[str, str]) -> str:
    """Compose's ``${NAME:?message}`` / ``${NAME:-default}`` / ``${NAME}`` interpolation."""

    def one(m: re.Match[str]) -> str:
        name, op, arg = m.group(1), m.group(2), m.group(3)
        value = env.get(name, "")
        if op == ":?" and not value:
            raise AssertionError(f"compose would refuse to start: {arg}")
        if op == ":-" and not value:
            return arg or ""
        return value

    return re.sub(r"\$\{(\w+)(?:(:\?|:-)([^}]*))?\}", one, text)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _sandboxed(text: str, old: str, new: str) -> str:
    assert old in text, f"{old!r} no longer in the compose command: update this test"
    return text.replace(old, new)


def _service(command: str, env: dict[str, str], port: int, log: Path) -> subprocess.Popen[bytes]:
    command = _sandboxed(command, "--host 0.0.0.0 --port 8000", f"--host 127.0.0.1 --port {port}")
    with log.open("ab") as out:
        proc = subprocess.Popen(
            ["sh", "-c", command],
            stdout=out,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        assert proc.poll() is None, log.read_text()[-3000:]
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1.0).status_code == 200:
                return proc
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    raise AssertionError("the service did not become ready: " + log.read_text()[-3000:])


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


@pytest.mark.postgres
def test_the_compose_stack_starts_registers_and_ingests(postgres_url: str, tmp_path: Path) -> None:
    compose = _compose()
    service, simulator = compose["services"]["service"], compose["services"]["simulator"]
    assert service["entrypoint"] == ["sh", "-c"]
    secrets_env = {
        "SCOURWATCH_ADMIN_TOKEN": secrets.token_urlsafe(32),
        "SCOURWATCH_INGEST_TOKEN": secrets.token_urlsafe(32),
    }
    # the variables compose reads from the operator's shell are required, with a message
    with pytest.raises(AssertionError, match="SCOURWATCH_ADMIN_TOKEN"):
        _interpolate(json.dumps(service["environment"]), {})
    environment = json.loads(_interpolate(json.dumps(service["environment"]), secrets_env))
    assert environment["SCOURWATCH_DATABASE_URL"].startswith("postgresql+psycopg://")
    environment["SCOURWATCH_DATABASE_URL"] = postgres_url
    env = {
        **{k: v for k, v in os.environ.items() if not k.startswith("SCOURWATCH_")},
        **environment,
        "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
    }
    (command,) = service["command"]
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    log = tmp_path / "service.log"
    proc = _service(command, env, port, log)
    try:
        # the healthcheck's URL answers, and the two tokens work with their roles
        admin = {"Authorization": f"Bearer {secrets_env['SCOURWATCH_ADMIN_TOKEN']}"}
        ingest = {"Authorization": f"Bearer {secrets_env['SCOURWATCH_INGEST_TOKEN']}"}
        assert httpx.get(f"{url}/v1/bridges", headers=admin).status_code == 200
        assert httpx.get(f"{url}/v1/bridges", headers=ingest).status_code == 403
        # the simulator's command (arguments of the image's `scourwatch` entrypoint)
        args = json.loads(_interpolate(json.dumps(simulator["command"]), secrets_env))
        args = json.loads(_sandboxed(json.dumps(args), '"http://service:8000"', f'"{url}"'))
        short = ["--events", "12", "--baseline-events", "10", "--onset", "11", "--quiet"]
        played = subprocess.run(
            [str(BIN / "scourwatch"), *args, *short],
            capture_output=True,
            text=True,
            timeout=300,
            check=False,
            env=env,
        )
        assert played.returncode == 0, played.stdout + played.stderr
        bridges = httpx.get(f"{url}/v1/bridges", headers=admin).json()["bridges"]
        assert len(bridges) == 1 and bridges[0]["events_stored"] == 12, bridges
    finally:
        _stop(proc)
    # a restart of the container runs the same command on the same database: the tokens are
    # already there, and the service comes up again
    proc = _service(command, env, port, log)
    _stop(proc)
    text = log.read_text()
    assert text.count("is already stored as id") == 2, text[-3000:]
    assert secrets_env["SCOURWATCH_ADMIN_TOKEN"] not in text  # never printed


def test_the_image_default_command_creates_the_database_and_asks_for_a_token(
    tmp_path: Path,
) -> None:
    """``CMD`` of the Dockerfile on an empty /data: it migrates, then refuses to listen beyond
    loopback without a token, naming the command that makes one (nothing is bound)."""
    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    entrypoint = json.loads(re.search(r"^ENTRYPOINT (.+)$", dockerfile, re.M).group(1))  # type: ignore[union-attr]
    cmd = json.loads(re.search(r"^CMD (.+)$", dockerfile, re.M).group(1))  # type: ignore[union-attr]
    data_dir = re.search(r"^ENV SCOURWATCH_DATA_DIR=(\S+)$", dockerfile, re.M)
    assert entrypoint == ["scourwatch"] and data_dir is not None
    env = {
        **{k: v for k, v in os.environ.items() if not k.startswith("SCOURWATCH_")},
        "SCOURWATCH_DATA_DIR": str(tmp_path / "data"),
    }
    (tmp_path / "data").mkdir()  # the image makes /data
    proc = subprocess.run(
        [str(BIN / "scourwatch"), *cmd], capture_output=True, text=True, timeout=60, env=env
    )
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "no token is configured" in proc.stderr and "token create --role admin" in proc.stderr
    assert list((tmp_path / "data").iterdir()), "the database was not created"
    made = subprocess.run(
        [str(BIN / "scourwatch"), "token", "create", "--role", "admin"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert made.returncode == 0 and made.stdout.startswith("sw_"), made.stderr


def _dockerfile_copies() -> list[str]:
    """The build-context paths the Dockerfile copies before ``pip install``."""
    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    sources: list[str] = []
    for line in re.findall(r"^COPY (.+)$", dockerfile, re.M):
        *srcs, _dest = line.split()
        sources += srcs
    return sources


def test_the_image_installs_from_only_what_the_dockerfile_copies(tmp_path: Path) -> None:
    """``pip install .`` in the image sees only the copied files: build the wheel from exactly
    those (with the pinned build backend, as the image does), so a file that pyproject.toml
    names (readme, licence) or a package left out of the COPY lines fails here, not in a
    ``docker build``; the wheel carries the licence and the package data the service reads."""
    context = tmp_path / "context"
    context.mkdir()
    ignored = shutil.ignore_patterns("__pycache__", "*.pyc")
    for src in _dockerfile_copies():
        path = ROOT / src
        assert path.exists(), f"the Dockerfile copies {src!r}, which is not in the repository"
        if path.is_dir():
            shutil.copytree(path, context / src, ignore=ignored)
        else:
            shutil.copy2(path, context / src)
    out = tmp_path / "wheel"
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(out), "."],
        cwd=context,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    (wheel,) = out.glob("scourwatch-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names), names[-20:]
    for wanted in ("storage/alembic.ini", "service/dashboard/static/vendor/uPlot.LICENSE"):
        assert wanted in names, f"{wanted} is not in the image's install"
    # the packages pyproject.toml finds are the ones the image copies
    packages = {n.split("/")[0] for n in names if n.endswith("__init__.py")}
    assert packages == {"scourwatch", "service", "simulator", "storage"}, packages
