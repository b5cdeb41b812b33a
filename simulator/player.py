"""The external party as a live process: post each event to the service as it is "recorded".

``POST {url}/v1/bridges/{bridge_id}/events`` with ``Authorization: Bearer TOKEN`` and the wire
event as JSON (contract 4). 201 (stored) and 200 (exact duplicate) are success; network errors
and 5xx are retried with exponential back-off, always with the same body, so a retry is
idempotent (the ``event_id`` identifies the event) and nothing is ever counted twice; 408 and 429
are retried the same way, waiting at least as long as a ``Retry-After`` header asks (seconds or
an HTTP date, at most ``max_retry_after_s``). Any other status (409 conflict, 404, 401/403, 422,
413) stops the player with :class:`~simulator.errors.DeliveryError`, and so do errors a retry
cannot mend: a URL that is not ``http(s)://host[:port]`` is refused before anything is
simulated, and an unsupported protocol or a malformed request is never retried.

With an admin token the player registers the bridge first (``PUT /v1/bridges/{id}``), but only
when ``GET /v1/bridges/{id}`` says it is not registered: a registered bridge keeps what its
operator gave it, and how it differs from the scenario is said; ``replace_registration``
overwrites it deliberately.
"""

from __future__ import annotations

import email.utils
import json
import math
import ssl
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import httpx

from simulator.dataset import manifest, simulate_events
from simulator.errors import DeliveryError, ScenarioError
from simulator.scenario import Scenario

RETRYABLE_STATUS = frozenset({408, 429})  # besides every 5xx
#: transport errors no retry can mend (the others, connect errors and timeouts, are retried)
PERMANENT_ERRORS: tuple[type[Exception], ...] = (
    httpx.UnsupportedProtocol,
    httpx.LocalProtocolError,
    httpx.InvalidURL,
)


def tls_failure(exc: BaseException) -> ssl.SSLError | None:
    """The TLS error under a transport error (an https:// URL of a plain-HTTP service, a
    certificate that does not verify): no retry mends it."""
    seen: BaseException | None = exc
    for _ in range(10):
        if seen is None:
            return None
        if isinstance(seen, ssl.SSLError):
            return seen
        seen = seen.__cause__ or seen.__context__
    return None


def check_service_url(url: str) -> None:
    """Refuse a service URL that can never work: not ``http(s)://host[:port]``.

    Raises
    ------
    DeliveryError
        Naming the URL and what is wrong with it.
    """
    example = "e.g. http://127.0.0.1:8000"
    try:
        parsed = httpx.URL(url)
        port = parsed.port
    except (httpx.InvalidURL, ValueError) as exc:
        raise DeliveryError(f"service URL {url!r} is malformed ({exc}); {example}") from None
    if parsed.scheme not in ("http", "https"):
        raise DeliveryError(f"service URL {url!r} must start with http:// or https:// ({example})")
    if not parsed.host:
        raise DeliveryError(f"service URL {url!r} has no host ({example})")
    if port is not None and not 1 <= port <= 65535:
        raise DeliveryError(f"service URL {url!r}: port {port} is not in 1-65535")
    if parsed.path not in ("", "/") or parsed.query or parsed.fragment:
        raise DeliveryError(
            f"service URL {url!r} must be the service's root, without a path, query or "
            f"fragment ({example}; the player adds /v1/…)"
        )


@dataclass
class PlayReport:
    """What happened while playing (mutable counters, filled as events go out)."""

    sent: int = 0
    created: int = 0
    duplicates: int = 0
    retries: int = 0
    statuses: dict[int, int] = field(default_factory=dict)
    last_event_id: str | None = None  # the last event delivered (they go in sequence order)


#: the slowest ``--rate``: one event a day. 1e-300 posted one event and then raised
#: OverflowError (a sleep of 1e300 s), 1e-9 would wait 32 years between events
MIN_RATE_EVENTS_PER_S = 1.0 / 86400.0


def check_rate(rate_events_per_s: float | None) -> None:
    """Refuse a ``--rate`` that is not a positive, finite number of events per second, or is
    slower than one event a day."""
    if rate_events_per_s is not None and not 0 < rate_events_per_s < math.inf:
        raise ScenarioError(
            "rate_events_per_s", f"must be > 0 events per second, not {rate_events_per_s!r}"
        )
    if rate_events_per_s is not None and rate_events_per_s < MIN_RATE_EVENTS_PER_S:
        raise ScenarioError(
            "rate_events_per_s",
            f"must be at least one event a day ({MIN_RATE_EVENTS_PER_S:.3g} events per "
            f"second), not {rate_events_per_s:g}",
        )


def retry_after_s(resp: httpx.Response, *, now_s: float | None = None) -> float | None:
    """The wait a response's ``Retry-After`` header asks for [s]: delta-seconds or an HTTP
    date (RFC 9110 §10.2.3); None when absent or unreadable."""
    value = resp.headers.get("Retry-After", "").strip()
    if not value:
        return None
    if value.isascii() and value.isdigit():  # '²'.isdigit() is True too
        return float(value)
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    now = time.time() if now_s is None else now_s
    return max(0.0, when.timestamp() - now)


def _is_retryable(status: int) -> bool:
    return status >= 500 or status in RETRYABLE_STATUS


def _request_with_retry(
    client: httpx.Client,
    method: str,
    path: str,
    *,
    what: str,
    body: dict[str, Any] | None = None,
    headers: dict[str, str] | None = None,
    report: PlayReport | None = None,
    backoff_s: float,
    max_backoff_s: float,
    max_attempts: int,
    sleep: Callable[[float], None],
    max_retry_after_s: float = 120.0,
) -> httpx.Response:
    """Send one request until it gets an answer that is not retryable; return that answer.

    Network errors, 5xx, 408 and 429 are retried with exponential back-off (at least the
    ``Retry-After`` asked, at most ``max_retry_after_s``); ``what`` names the request in the
    :class:`DeliveryError` raised for errors no retry can mend or after ``max_attempts``."""
    delay = backoff_s
    last: str = ""
    for attempt in range(1, max_attempts + 1):
        asked: float | None = None
        try:
            resp = client.request(method, path, json=body, headers=headers)
        except PERMANENT_ERRORS as exc:
            raise DeliveryError(f"{what}: {type(exc).__name__}: {exc} (not retried)") from None
        except httpx.TransportError as exc:
            tls = tls_failure(exc)
            if tls is not None:
                raise DeliveryError(
                    f"{what}: TLS failed ({tls.reason or tls}; an https:// URL of a service "
                    "that speaks plain HTTP, or a certificate that does not verify; not retried)"
                ) from None
            last = f"{type(exc).__name__}: {exc}"
        else:
            if report is not None:
                report.statuses[resp.status_code] = report.statuses.get(resp.status_code, 0) + 1
            if not _is_retryable(resp.status_code):
                return resp
            last = f"HTTP {resp.status_code}"
            asked = retry_after_s(resp)
        if attempt < max_attempts:
            if report is not None:
                report.retries += 1
            sleep(delay if asked is None else max(delay, min(asked, max_retry_after_s)))
            delay = min(max_backoff_s, delay * 2)
    raise DeliveryError(f"{what}: gave up after {max_attempts} tries ({last})")


def _post_with_retry(
    client: httpx.Client,
    path: str,
    body: dict[str, Any],
    *,
    report: PlayReport,
    backoff_s: float,
    max_backoff_s: float,
    max_attempts: int,
    sleep: Callable[[float], None],
    max_retry_after_s: float = 120.0,
) -> int:
    what = f"event {body.get('event_id')}"
    resp = _request_with_retry(
        client,
        "POST",
        path,
        what=what,
        body=body,
        report=report,
        backoff_s=backoff_s,
        max_backoff_s=max_backoff_s,
        max_attempts=max_attempts,
        sleep=sleep,
        max_retry_after_s=max_retry_after_s,
    )
    if resp.status_code not in (200, 201):
        raise DeliveryError(
            f"{what}: HTTP {resp.status_code}: {resp.text[:500]}", status_code=resp.status_code
        )
    return resp.status_code


def post_events(
    events: Iterable[dict[str, Any]],
    *,
    client: httpx.Client,
    bridge_id: str,
    rate_events_per_s: float | None = None,
    backoff_s: float = 0.2,
    max_backoff_s: float = 10.0,
    max_attempts: int = 12,
    on_event: Callable[[dict[str, Any], int], None] | None = None,
    sleep: Callable[[float], None] = time.sleep,
    report: PlayReport | None = None,
) -> PlayReport:
    """Post events one by one, at most ``rate_events_per_s`` new ones per second. [1/s]

    A duplicate (an event the service already had) takes no slot: the event after it goes
    without waiting, so a resumed run posts what the service has at once (a duplicate that
    follows a new event waits for that event's slot, as the answer is not known before).

    ``report`` (a new one by default) is filled as events go out, so that a caller interrupted
    or stopped by :class:`DeliveryError` can say how far it got."""
    check_rate(rate_events_per_s)
    report = PlayReport() if report is None else report
    path = f"/v1/bridges/{bridge_id}/events"
    interval = None if not rate_events_per_s else 1.0 / rate_events_per_s
    next_at = time.monotonic()
    for event in events:
        if interval is not None:
            wait = next_at - time.monotonic()
            if wait > 0:
                sleep(wait)
            posted_at = time.monotonic()
        status = _post_with_retry(
            client,
            path,
            event,
            report=report,
            backoff_s=backoff_s,
            max_backoff_s=max_backoff_s,
            max_attempts=max_attempts,
            sleep=sleep,
        )
        report.sent += 1
        report.last_event_id = event.get("event_id")
        if status == 201:
            report.created += 1
            if interval is not None:
                next_at = max(next_at, posted_at) + interval
        else:
            # an event the service already had (a resumed run) takes no slot of the rate: at
            # a live-like rate, resuming after 900 events had re-sent them for 25 hours
            report.duplicates += 1
        if on_event is not None:
            on_event(event, status)
    return report


#: the registration fields the manifest gives, compared with a registered bridge's [m, events]
COMPARED_FIELDS = ("spans_m", "pier_positions_m", "length_m", "baseline_events", "bridge_start_m")


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, int | float) and isinstance(b, int | float):
        return math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)
    return bool(a == b)


def registration_differences(registered: dict[str, Any], body: dict[str, Any]) -> list[str]:
    """How a registered bridge (the ``GET /v1/bridges/{id}`` document) differs from the
    registration the player would make: geometry, ``baseline_events``, ``bridge_start_m``."""
    mine = {**body, "bridge_start_m": body.get("bridge_start_m")}
    return [
        f"{name} {json.dumps(registered.get(name))} registered, "
        f"{json.dumps(mine[name])} in the scenario"
        for name in COMPARED_FIELDS
        if not _same(registered.get(name), mine[name])
    ]


def register_bridge(
    client: httpx.Client,
    sc: Scenario,
    *,
    admin_token: str,
    replace: bool = False,
    warn: Callable[[str], None] | None = None,
    backoff_s: float = 0.2,
    max_backoff_s: float = 10.0,
    max_attempts: int = 12,
    sleep: Callable[[float], None] = time.sleep,
) -> int:
    """Register the scenario's bridge (``PUT /v1/bridges/{id}`` with the manifest's bridge plus
    ``baseline_events``) when it is not registered yet; return the status that decided it.

    A registered bridge is kept as it is (``GET`` 200), its operator's settings and all, and
    ``warn`` is told how it differs from the scenario's; ``replace`` overwrites it (the service
    refuses that with 409 once processing has started). Both requests are retried like the
    events (network errors, 5xx, 408, 429; a PUT of the same body is idempotent)."""
    man = manifest(sc)
    body = {**man["bridge"], "baseline_events": man["baseline_events"]}
    body.pop("id")
    path = f"/v1/bridges/{sc.bridge_id}"
    headers = {"Authorization": f"Bearer {admin_token}"}
    retry: dict[str, Any] = {
        "headers": headers,
        "backoff_s": backoff_s,
        "max_backoff_s": max_backoff_s,
        "max_attempts": max_attempts,
        "sleep": sleep,
    }
    at = f"at {client.base_url}"
    try:
        found = _request_with_retry(
            client, "GET", path, what=f"looking up bridge {sc.bridge_id} {at}", **retry
        )
        if found.status_code == 200 and not replace:
            registered = found.json()
            if not isinstance(registered, dict):
                raise DeliveryError(
                    f"looking up bridge {sc.bridge_id} {at}: the answer is JSON but not an "
                    f"object ({found.text[:80]!r}): not a scourwatch service?"
                )
            differences = registration_differences(registered, body)
            if differences and warn is not None:
                warn(
                    f"bridge {sc.bridge_id} is already registered and is kept as it is, which "
                    f"differs from the scenario: {'; '.join(differences)} "
                    "(--replace-registration overwrites the registration with the scenario's)"
                )
            return 200
        if found.status_code not in (200, 404):
            raise DeliveryError(
                f"looking up bridge {sc.bridge_id}: HTTP {found.status_code}: {found.text[:500]}",
                status_code=found.status_code,
            )
        # without replace the PUT only creates (If-None-Match: *): a bridge registered by
        # someone else since the GET above is kept, not overwritten
        put = retry if replace else {**retry, "headers": {**headers, "If-None-Match": "*"}}
        resp = _request_with_retry(
            client, "PUT", path, what=f"registering bridge {sc.bridge_id} {at}", body=body, **put
        )
    except ValueError as exc:  # a 200 that is not JSON: not the service
        raise DeliveryError(f"looking up bridge {sc.bridge_id}: not JSON ({exc})") from None
    if resp.status_code == 412 and not replace:
        return register_bridge(
            client,
            sc,
            admin_token=admin_token,
            warn=warn,
            backoff_s=backoff_s,
            max_backoff_s=max_backoff_s,
            max_attempts=max_attempts,
            sleep=sleep,
        )
    if resp.status_code >= 400:
        hint = (
            " (nothing was replaced; play without --replace-registration to keep the registration)"
            if resp.status_code == 409
            else ""
        )
        raise DeliveryError(
            f"registering bridge {sc.bridge_id}: HTTP {resp.status_code}: {resp.text[:500]}" + hint,
            status_code=resp.status_code,
        )
    return resp.status_code


def play(
    sc: Scenario,
    *,
    url: str,
    token: str,
    rate_events_per_s: float | None = None,
    workers: int | None = None,
    admin_token: str | None = None,
    replace_registration: bool = False,
    warn: Callable[[str], None] | None = None,
    timeout_s: float = 30.0,
    backoff_s: float = 0.2,
    max_attempts: int = 12,
    on_event: Callable[[dict[str, Any], int], None] | None = None,
    report: PlayReport | None = None,
) -> PlayReport:
    """Simulate the scenario and post every event to the service at ``url`` as it is made.

    With ``admin_token`` the bridge is registered first unless it is registered already (see
    :func:`register_bridge`; ``replace_registration`` overwrites a registered one)."""
    check_service_url(url)
    check_rate(rate_events_per_s)
    simulated = simulate_events(sc, workers=workers)  # checked before the bridge is registered
    headers = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=timeout_s) as client:
        if admin_token:
            register_bridge(
                client,
                sc,
                admin_token=admin_token,
                replace=replace_registration,
                warn=warn,
                backoff_s=backoff_s,
                max_attempts=max_attempts,
            )
        events = (event for event, _ in simulated)
        return post_events(
            events,
            client=client,
            bridge_id=sc.bridge_id,
            rate_events_per_s=rate_events_per_s,
            backoff_s=backoff_s,
            max_attempts=max_attempts,
            on_event=on_event,
            report=report,
        )
