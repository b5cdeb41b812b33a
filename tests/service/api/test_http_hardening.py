"""What the security probe of 2026-12-21 found on the HTTP surface, each fixed: a revoked token
kept its alarm stream, made-up methods grew /metrics, a 500 had no X-Request-ID and was not
counted, no page forbade framing, HEAD was a 405, a trailing slash was redirected to the Host a
client sent, another site could log the browser in (login CSRF) and the login page's link could
leave the site."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from pathlib import Path
from typing import Any

import anyio.to_thread
import pytest
from api_support import Api, make_event

from service.auth import new_token
from service.dashboard.routes import _safe_next
from storage import repository

pytestmark = pytest.mark.anyio


async def _raise_an_alarm(api: Api) -> int:
    events = [make_event(i, scour=0.3 if i > 20 else 0.0) for i in range(1, 31)]
    r = await api.client.post("/v1/bridges/b1/events:bulk", json=events, headers=api.auth())
    assert r.status_code == 200 and r.json()["rejected"] == 0, r.text
    result = await anyio.to_thread.run_sync(api.process)
    assert result.alarm_changes >= 1
    status = (await api.client.get("/v1/bridges/b1", headers=api.auth("read"))).json()
    return int(status["open_alarms"][0]["id"])


def _second_reader(api: Api) -> tuple[str, int]:
    token = new_token()
    with api.db.write() as session:
        row = repository.add_token(session=session, token=token, role="read", name="pager")
        session.flush()
        return token, int(row.id)


def _revoke(api: Api, token_id: int) -> None:
    with api.db.write() as session:
        assert repository.revoke_token(session=session, token_id=token_id)


async def _newest_cursor(api: Api) -> int:
    feed = (await api.client.get("/v1/alarms?limit=1000", headers=api.auth("read"))).json()
    return int(feed["next_cursor"])


async def test_a_revoked_token_loses_its_alarm_stream(api: Api) -> None:
    """The stream had delivered the acknowledgement (and its comment) made after the token
    was revoked, and would have gone on for ever."""
    alarm_id = await _raise_an_alarm(api)
    token, token_id = _second_reader(api)
    cursor = await _newest_cursor(api)
    stream = asyncio.create_task(
        api.client.get(
            f"/v1/alarms/stream?after={cursor}&close_after_s=3",
            headers={"Authorization": f"Bearer {token}"},
        )
    )
    await asyncio.sleep(0.5)
    _revoke(api, token_id)
    r = await api.client.post(
        f"/v1/alarms/{alarm_id}/ack", json={"comment": "secret note"}, headers=api.auth()
    )
    assert r.status_code == 200, r.text
    api.app.state.notifier.notify()
    text = (await stream).text
    assert "secret note" not in text and "event: acknowledged" not in text, text
    assert "no longer valid" in text
    # a live token still gets it
    r = await api.client.get(
        f"/v1/alarms/stream?after={cursor}&close_after_s=0.3", headers=api.auth("read")
    )
    assert "event: acknowledged" in r.text and "secret note" in r.text


async def test_a_long_poll_of_a_revoked_token_gets_401(api: Api) -> None:
    alarm_id = await _raise_an_alarm(api)
    token, token_id = _second_reader(api)
    cursor = await _newest_cursor(api)
    poll = asyncio.create_task(
        api.client.get(
            f"/v1/alarms?after={cursor}&wait_s=5", headers={"Authorization": f"Bearer {token}"}
        )
    )
    await asyncio.sleep(0.4)
    _revoke(api, token_id)
    await api.client.post(f"/v1/alarms/{alarm_id}/ack", headers=api.auth())
    api.app.state.notifier.notify()
    r = await poll
    assert r.status_code == 401 and "changes" not in r.json(), r.text


async def test_made_up_methods_do_not_grow_the_metrics(api: Api) -> None:
    for i in range(5):
        r = await api.client.request(f"MADEUP{i}", "/healthz")
        assert r.status_code == 405
    r = await api.client.request("M" * 4000, "/healthz")
    assert r.status_code == 405
    metrics = (await api.client.get("/metrics", headers=api.auth("read"))).text
    assert "MADEUP" not in metrics and "MMMM" not in metrics
    assert 'scourwatch_http_requests_total{method="other",route="/healthz",status="405"} 6.0' in (
        metrics
    ), [line for line in metrics.splitlines() if "other" in line]


async def test_an_unexpected_failure_carries_its_request_id_and_is_counted(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(**_: Any) -> Any:
        raise RuntimeError("boom: a secret in the message")

    monkeypatch.setattr(repository, "list_bridges", broken)
    r = await api.client.get(
        "/v1/bridges", headers={**api.auth("read"), "X-Request-ID": "my-req-123"}
    )
    assert r.status_code == 500
    assert r.headers["content-type"] == "application/problem+json"
    assert r.headers["x-request-id"] == "my-req-123"
    assert "secret" not in r.text and "Traceback" not in r.text
    monkeypatch.undo()
    metrics = (await api.client.get("/metrics", headers=api.auth("read"))).text
    assert 'method="GET",route="/v1/bridges",status="500"} 1.0' in metrics


async def test_every_answer_forbids_framing_and_caching(api: Api) -> None:
    for path, headers in (
        ("/v1/bridges", api.auth("read")),
        ("/", {"Cookie": f"scourwatch_token={api.tokens['read']}"}),
        ("/login", {}),
        ("/v1/bridges/nope", api.auth("read")),
        ("/healthz", {}),
    ):
        r = await api.client.get(path, headers=headers)
        assert r.status_code in (200, 404), (path, r.status_code)
        assert r.headers["x-frame-options"] == "DENY", path
        assert r.headers["content-security-policy"] == "frame-ancestors 'none'", path
        assert r.headers["x-content-type-options"] == "nosniff", path
        assert r.headers["referrer-policy"] == "same-origin", path
        assert r.headers["cache-control"] == "no-store", path
    # a route's own Cache-Control stands (the dashboard's scripts may be cached a while)
    r = await api.client.get(
        "/dashboard/static/dashboard.js",
        headers={"Cookie": f"scourwatch_token={api.tokens['read']}"},
    )
    assert r.status_code == 200 and r.headers["cache-control"] == "private, max-age=300"


async def test_head_is_answered_wherever_get_is(api: Api) -> None:
    for path, headers in (
        ("/healthz", {}),
        ("/readyz", {}),
        ("/v1/bridges/b1", api.auth("read")),
        ("/", {"Cookie": f"scourwatch_token={api.tokens['read']}"}),
    ):
        got = await api.client.get(path, headers=headers)
        head = await api.client.head(path, headers=headers)
        assert head.status_code == got.status_code == 200, (path, head.status_code)
        assert head.content == b"", path
        assert head.headers["content-type"] == got.headers["content-type"], path
        assert int(head.headers["content-length"]) == len(got.content), path
    assert (await api.client.head("/v1/bridges/b1")).status_code == 401
    r = await api.client.head("/v1/alarms/stream", headers=api.auth("read"))
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")


async def test_a_trailing_slash_is_not_redirected_to_the_hosts_a_client_names(api: Api) -> None:
    r = await api.client.get("/v1/bridges/", headers={**api.auth("read"), "Host": "evil.example"})
    assert r.status_code == 404 and "location" not in r.headers
    assert r.headers["content-type"] == "application/problem+json"


async def test_another_site_cannot_log_the_browser_in(api: Api) -> None:
    """Login CSRF: a form on another site had put its author's token into the visitor's
    cookie; the visitor then read (and acted) as the attacker."""
    form = {"token": api.tokens["read"], "next": "/"}
    for headers in (
        {"Origin": "http://127.0.0.2:18203"},
        {"Sec-Fetch-Site": "cross-site"},
        {"Sec-Fetch-Site": "same-site", "Origin": "http://testserver"},
    ):
        r = await api.client.post("/login", data=form, headers=headers)
        assert r.status_code == 403 and "set-cookie" not in r.headers, (headers, r.text)
        assert "refused" in r.text
    for headers in ({"Origin": "http://testserver"}, {"Sec-Fetch-Site": "same-origin"}, {}):
        r = await api.client.post("/login", data=form, headers=headers)
        assert r.status_code == 303 and "scourwatch_token=" in r.headers["set-cookie"], headers


@pytest.mark.parametrize(
    "given",
    ["/\t/evil.example/", "/\n/evil.example", "/\r\n/x", "/ /evil.example", "/\x0b/x", "/\x00"],
)
def test_the_login_link_cannot_leave_the_site(given: str) -> None:
    assert _safe_next(given) == "/"


def test_the_login_link_keeps_a_local_path() -> None:
    assert _safe_next("/bridges/b1?batch=20#chart") == "/bridges/b1?batch=20#chart"


async def test_the_login_page_link_escapes_nothing_a_browser_drops(
    api_factory: Callable[..., Any],
) -> None:
    a: Api = await api_factory(with_tokens=False, base_url="http://127.0.0.1:8000")
    r = await a.client.get("/login", params={"next": "/\t/127.0.0.2:18203/"})
    assert r.status_code == 200 and 'href="/"' in r.text and "127.0.0.2" not in r.text


async def test_a_login_behind_a_tls_proxy_is_same_origin(api: Api) -> None:
    """The page is https:// at the proxy, the request reaches the service as http://."""
    form = {"token": api.tokens["read"], "next": "/"}
    r = await api.client.post(
        "/login", data=form, headers={"Origin": "https://testserver", "X-Forwarded-Proto": "https"}
    )
    assert r.status_code == 303, r.text
    r = await api.client.post("/login", data=form, headers={"Origin": "https://testserver"})
    assert r.status_code == 403


async def test_open_mode_takes_localhost_with_a_dot_and_no_host(
    api_factory: Callable[..., Any],
) -> None:
    a: Api = await api_factory(with_tokens=False, base_url="http://127.0.0.1:8000")
    r = await a.client.get("/v1/bridges", headers={"Host": "localhost.:8000"})
    assert r.status_code == 200, r.text
    r = await a.client.get("/v1/bridges", headers={"Host": ""})
    assert r.status_code == 200, r.text
    r = await a.client.get("/v1/bridges", headers={"Host": "localhost.evil.example"})
    assert r.status_code == 403


def test_signal_handlers_come_back_whatever_order_apps_stop_in() -> None:
    """Two apps in one thread that stopped in the order they started left the first one's
    handler installed; Ctrl-C then raised 'Event loop is closed' instead of KeyboardInterrupt."""
    import signal

    from service.api.alarms import FeedNotifier
    from service.app import wake_waiters_on_exit_signals

    original = signal.getsignal(signal.SIGINT)

    async def start() -> tuple[FeedNotifier, Any]:
        notifier = FeedNotifier()
        return notifier, wake_waiters_on_exit_signals(notifier)

    import asyncio

    loop_a, loop_b = asyncio.new_event_loop(), asyncio.new_event_loop()
    try:
        _a, restore_a = loop_a.run_until_complete(start())
        _b, restore_b = loop_b.run_until_complete(start())
        restore_a()
        restore_b()
    finally:
        loop_a.close()
        loop_b.close()
    assert signal.getsignal(signal.SIGINT) is original
    # and a wrapper whose loop is closed still hands the signal on
    loop_c = asyncio.new_event_loop()
    _c, restore_c = loop_c.run_until_complete(start())
    loop_c.close()
    try:
        with pytest.raises(KeyboardInterrupt):
            signal.getsignal(signal.SIGINT)(signal.SIGINT, None)  # type: ignore[operator]
    finally:
        restore_c()
    assert signal.getsignal(signal.SIGINT) is original


async def test_an_app_without_auto_upgrade_creates_no_sqlite_file_or_directory(
    tmp_path: Path,
) -> None:
    """create_app made the database's directory (and the connection an empty file) before it
    refused the missing schema; `serve` checks this itself, the library did not."""
    from service.app import create_app
    from service.config import Settings
    from storage import migrate

    missing = tmp_path / "typo" / "scourwatch.db"
    app = create_app(Settings(database_url=f"sqlite:///{missing}", background_processing=False))
    with pytest.raises(migrate.SchemaOutOfDateError, match="no SQLite database at"):
        async with app.router.lifespan_context(app):
            pass
    assert not missing.parent.exists()
    made = create_app(
        Settings(
            database_url=f"sqlite:///{missing}", background_processing=False, auto_upgrade=True
        )
    )
    async with made.router.lifespan_context(made):
        pass
    assert missing.is_file()


@pytest.mark.parametrize(
    ("method", "path", "allow"),
    [
        ("DELETE", "/v1/bridges/b1", "GET, HEAD, PUT"),
        ("PATCH", "/v1/bridges", "GET, HEAD"),
        ("GET", "/v1/bridges/b1/events:bulk", "POST"),
    ],
)
async def test_a_405_names_every_method_of_the_path(
    api: Api, method: str, path: str, allow: str
) -> None:
    """Starlette's 405 named the methods of the first route matching the path only: DELETE of
    a bridge answered "Allow: PUT", although GET and HEAD work there too."""
    r = await api.client.request(method, path, headers=api.auth())
    assert r.status_code == 405, r.text
    assert r.headers["allow"] == allow
    assert r.headers["content-type"].startswith("application/problem+json")
