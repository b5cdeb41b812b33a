"""Property-based run of schemathesis against the OpenAPI schema of a live server: no 5xx.

Bounded: a few examples per operation, under a minute in total.
"""

from __future__ import annotations

import os
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import schemathesis
from api_support import EXE, start_serve
from hypothesis import HealthCheck, given, settings


def _cli(*args: str) -> str:
    return subprocess.run(
        [EXE, *args], check=True, capture_output=True, text=True, timeout=120
    ).stdout.strip()


@pytest.fixture
def live(database_url: str, tmp_path: Path) -> Iterator[tuple[str, str]]:
    _cli("db", "upgrade", "--db", database_url)
    token = _cli("token", "create", "--role", "admin", "--db", database_url)
    settings = {"SCOURWATCH_LONG_POLL_MAX_S": "0.2", "SCOURWATCH_MAX_BULK_EVENTS": "20"}
    with (tmp_path / "server.log").open("wb") as log:
        proc, url = start_serve(database_url, settings=settings, inherit_settings=True, log=log)
    try:
        httpx.put(
            url + "/v1/bridges/b1",
            json={"name": "B", "spans_m": [20.0] * 3, "pier_positions_m": [20.0, 40.0],
                  "baseline_events": 8},
            headers={"Authorization": f"Bearer {token}"},
        ).raise_for_status()  # fmt: skip
        yield url, token
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=20)
    log = (tmp_path / "server.log").read_text()
    assert "Traceback" not in log, log[-3000:]


def test_no_server_errors_anywhere(live: tuple[str, str]) -> None:
    url, token = live
    schema = schemathesis.openapi.from_url(url + "/openapi.json")
    headers = {"Authorization": f"Bearer {token}"}
    failures: list[str] = []
    n_ops = 0
    for result in schema.get_all_operations():
        operation = result.ok()
        if operation.path.endswith("/stream"):
            continue  # an endless response by design; covered by test_api
        n_ops += 1

        @settings(
            max_examples=6,
            deadline=None,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        @given(case=operation.as_strategy())
        def check(case: schemathesis.Case) -> None:
            response = case.call(base_url=url, headers=headers, timeout=30)
            if response.status_code >= 500:
                failures.append(f"{case.method} {case.formatted_path}: {response.status_code}")
            if response.status_code >= 400:
                content_type = response.headers.get("content-type") or [""]
                if isinstance(content_type, list):
                    content_type = content_type[0]
                assert str(content_type).startswith("application/problem+json"), (
                    case.method,
                    case.path,
                    response.status_code,
                )

        check()
    assert n_ops >= 11
    assert failures == []
