"""The FastAPI application factory and the background processing scheduler."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
import signal
import threading
import time
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any

import anyio.to_thread
from fastapi import FastAPI
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service import __version__
from service.api import alarms, bridges, events, health
from service.api.alarms import FeedNotifier
from service.config import Settings
from service.dashboard import mount_dashboard
from service.errors import (
    PayloadTooLargeError,
    UnsupportedMediaTypeError,
    error_response,
    install_handlers,
    unexpected_error,
)
from service.metrics import Metrics
from service.processing import ChunkReport, Processor
from storage import migrate, repository
from storage.db import Database, open_database

logger = logging.getLogger("scourwatch.service")
processing_logger = logging.getLogger("scourwatch.processing")
access_logger = logging.getLogger("scourwatch.access")

#: the event routes: their own body limits, and the count of requests refused before their
#: events were read
_INGEST_PATH = re.compile(r"^/v1/bridges/[^/]+/events(:bulk)?$")
#: an X-Request-ID a client may choose (else one is made up)
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,64}$")
#: the methods the request metrics name; any other is counted as ``other``
_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
#: on every answer that does not set its own: no page of the service may be framed by another
#: site (clickjacking the dashboard's buttons), no type sniffing, no Referer with the
#: dashboard's URLs, and nothing kept in shared or browser caches (alarms, tokens' names)
SECURITY_HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Content-Security-Policy": "frame-ancestors 'none'",
    # not no-referrer: under it a browser sends "Origin: null" on the page's own form posts
    # (the login form), which the cross-site check must refuse
    "Referrer-Policy": "same-origin",
    "Cache-Control": "no-store",
}


#: longest wait before a bridge whose processing passes keep failing is tried again [s]
MAX_RETRY_DELAY_S = 60.0


class Scheduler:
    """Runs :meth:`Processor.process_bridge` in worker threads, one task per bridge.

    ``kick(bridge_id)`` after an ingest; a sweep every ``sweep_interval_s`` finds work left by
    other workers, restarts and gap timeouts. Nothing here is needed for correctness: the
    processor's transactions are.
    """

    def __init__(
        self,
        processor: Processor,
        *,
        notifier: FeedNotifier,
        metrics: Metrics,
        sweep_interval_s: float,
        enabled: bool,
    ) -> None:
        self.processor = processor
        self.notifier = notifier
        self.metrics = metrics
        self.sweep_interval_s = sweep_interval_s
        self.enabled = enabled
        self._tasks: dict[str, asyncio.Task[None]] = {}
        self._again: set[str] = set()
        self._sweeper: asyncio.Task[None] | None = None
        #: consecutive failed passes per bridge (for the back-off)
        self._failures: dict[str, int] = {}
        #: set by stop(): no new pass, no back-off wait
        self._stopped = asyncio.Event()

    def retry_delay_s(self, failures: int) -> float:
        """Wait after the ``failures``-th failed pass in a row over a bridge: the sweep
        interval, doubled with every further failure, at most ``MAX_RETRY_DELAY_S``. [s]"""
        return float(min(self.sweep_interval_s * 2.0 ** (failures - 1), MAX_RETRY_DELAY_S))

    def kick(self, bridge_id: str) -> None:
        """Ask for a processing pass over ``bridge_id`` (call on the event loop)."""
        if not self.enabled or self._stopped.is_set():
            return
        self._again.add(bridge_id)
        if bridge_id not in self._tasks:
            self._tasks[bridge_id] = asyncio.get_running_loop().create_task(self._work(bridge_id))

    async def _work(self, bridge_id: str) -> None:
        try:
            while bridge_id in self._again:
                self._again.discard(bridge_id)
                start = time.perf_counter()
                try:
                    result = await anyio.to_thread.run_sync(
                        self.processor.process_bridge, bridge_id
                    )
                except Exception as exc:
                    # e.g. the database is unreachable (what the engine raises is recorded as
                    # the bridge's last_error by the processor): retry, backing off
                    failures = self._failures.get(bridge_id, 0) + 1
                    self._failures[bridge_id] = failures
                    delay_s = self.retry_delay_s(failures)
                    logger.error(
                        "processing %s failed: %s (retry in %.3g s)",
                        bridge_id,
                        type(exc).__name__,
                        delay_s,
                        extra={"bridge_id": bridge_id, "error": type(exc).__name__},
                    )
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(self._stopped.wait(), delay_s)
                    continue
                self._failures.pop(bridge_id, None)
                self.metrics.process_seconds.observe(time.perf_counter() - start)
                if result.halted is not None:
                    processing_logger.error(
                        "processing of %s halted: %s",
                        bridge_id,
                        result.halted,
                        extra={"bridge_id": bridge_id, "reason": result.halted},
                    )
                if result.alarm_changes:
                    self.notifier.notify()
        finally:
            self._tasks.pop(bridge_id, None)

    def _bridges_with_work(self) -> list[str]:
        out = []
        with self.processor.db.read() as session:
            for bridge in repository.list_bridges(session=session):
                proc = repository.get_processing(session=session, bridge_id=bridge.id)
                top = repository.max_sequence(session=session, bridge_id=bridge.id)
                if (
                    proc is not None
                    and proc.last_error is None  # halted until the registration changes
                    and top > proc.processed_through_sequence
                ):
                    out.append(bridge.id)
        return out

    async def _sweep(self) -> None:
        failures = 0  # in a row: backed off like a failing bridge (it had logged every second)
        while True:
            delay_s = self.sweep_interval_s
            try:
                for bridge_id in await anyio.to_thread.run_sync(self._bridges_with_work):
                    self.kick(bridge_id)
                failures = 0
            except Exception as exc:
                failures += 1
                delay_s = self.retry_delay_s(failures)
                logger.error("sweep failed: %s (retry in %.3g s)", type(exc).__name__, delay_s)
            await asyncio.sleep(delay_s)

    def start(self) -> None:
        """Start the sweeper (on the running loop)."""
        if self.enabled and self._sweeper is None:
            self._sweeper = asyncio.get_running_loop().create_task(self._sweep())

    async def stop(self) -> None:
        """Stop the sweeper and the passes: a running pass ends after its current transaction
        (:meth:`Processor.stop`, checked between transactions), a bridge waiting to retry
        stops waiting; returns when no pass runs any more."""
        self.processor.stop()
        if self._sweeper is not None:
            self._sweeper.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._sweeper
            self._sweeper = None
        self._again.clear()
        self._stopped.set()  # ends a back-off wait at once
        # never cancel a task that waits for its worker thread: that would not stop the
        # thread, only stop waiting for it while the database is closed under it
        tasks = list(self._tasks.values())
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)


#: the two routes that read (and limit) their own bodies, with the larger event limits


class BodyLimitMiddleware:
    """413 for any body over its limit (declared or streamed/chunked).

    The event routes (``POST /v1/bridges/{id}/events`` and ``…/events:bulk``) stream their
    bodies and apply their own limits; every other body (at most ``limit_bytes``) is read here
    before the route runs, so an oversized chunked body is a 413 rather than FastAPI's 400 for
    a body it could not read.
    """

    def __init__(
        self, app: ASGIApp, *, limit_bytes: int, event_limit_bytes: int, bulk_limit_bytes: int
    ) -> None:
        self.app = app
        self.limit_bytes = limit_bytes
        self.event_limit_bytes = event_limit_bytes
        self.bulk_limit_bytes = bulk_limit_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path = str(scope.get("path", ""))
        route = _INGEST_PATH.fullmatch(path) if scope.get("method") == "POST" else None
        events = route is not None
        if route is None:
            limit = self.limit_bytes
        else:  # each event route's own limit, so that a 413 names the one that applies
            limit = self.bulk_limit_bytes if route.group(1) else self.event_limit_bytes
        too_large = PayloadTooLargeError(f"body is over the limit of {limit} bytes")
        for name, value in scope.get("headers", []):
            if name == b"content-length" and value.isdigit() and int(value) > limit:
                await error_response(too_large, instance=path)(scope, receive, send)
                return
        if not events:
            await self._buffered(scope, receive, send, too_large)
            return
        received = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise too_large
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except PayloadTooLargeError as exc:
            if started:
                raise
            await error_response(exc, instance=path)(scope, receive, send)

    async def _buffered(
        self, scope: Scope, receive: Receive, send: Send, too_large: PayloadTooLargeError
    ) -> None:
        """Read the whole (small) body, 413 past the limit, then run the app on it."""
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.limit_bytes:
                await error_response(too_large, instance=scope["path"])(scope, receive, send)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()  # http.disconnect, for long polls and streams

        await self.app(scope, replay, send)


class ContentEncodingMiddleware:
    """415 for a body in any ``Content-Encoding`` but ``identity``: the service decodes none
    (a gzip body was read as malformed JSON). The answer says so (RFC 9110 §15.5.16), with
    ``Accept-Encoding: identity``."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            for name, value in scope.get("headers", []):
                if name != b"content-encoding":
                    continue
                codings = [c.strip().lower() for c in value.split(b",")]
                if all(c in (b"", b"identity") for c in codings):
                    continue
                given = value.decode("latin-1")[:40]
                refused = UnsupportedMediaTypeError(
                    f"Content-Encoding '{given}' is not supported; send the body uncompressed",
                    errors=[{"field": "Content-Encoding", "message": "only identity is supported"}],
                    headers={"Accept-Encoding": "identity"},
                )
                await error_response(refused, instance=scope["path"])(scope, receive, send)
                return
        await self.app(scope, receive, send)


class HeadMiddleware:
    """HEAD wherever GET is (RFC 9110 §9.3.2): the route runs as GET and its answer is sent
    without the body (the headers, ``Content-Length`` included, are those of the GET). A
    stream's HEAD ends with its headers."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") != "HEAD":
            await self.app(scope, receive, send)
            return
        done = False

        inner = {**scope, "method": "GET"}

        async def headers_only(message: Message) -> None:
            nonlocal done
            if message["type"] == "http.response.start" and "route" in inner:
                # the route the router matched, for the request metrics and the access log
                # (read as soon as the answer starts)
                scope["route"] = inner["route"]
            if message["type"] == "http.response.body":
                if done:
                    return
                done = True
                message = {"type": "http.response.body", "body": b"", "more_body": False}
            await send(message)

        async def receive_until_done() -> Message:
            if done:  # a stream waiting for the client sees it gone once its headers were sent
                return {"type": "http.disconnect"}
            return await receive()

        await self.app(inner, receive_until_done, headers_only)


def _client_went_away(exc: BaseException) -> bool:
    """Whether ``exc`` only says that the client disconnected before it was answered."""
    return isinstance(exc, ClientDisconnect) or (
        isinstance(exc, RuntimeError) and str(exc) == "No response returned."
    )


#: the notifiers of the apps running in this process (their loops), woken by SIGTERM/SIGINT
_WAITERS: dict[FeedNotifier, asyncio.AbstractEventLoop] = {}
#: the handlers that were installed before :func:`_on_exit_signal`, handed every signal on
_PREVIOUS_HANDLERS: dict[int, Any] = {}


def _on_exit_signal(signum: int, frame: Any) -> None:
    for notifier, loop in list(_WAITERS.items()):
        with contextlib.suppress(RuntimeError):  # its loop is closed: nothing to wake
            loop.call_soon_threadsafe(notifier.close)
    installed = _PREVIOUS_HANDLERS.get(signum)
    if installed is not None:
        installed(signum, frame)


def wake_waiters_on_exit_signals(notifier: FeedNotifier) -> Callable[[], None]:
    """On SIGTERM or SIGINT, close ``notifier`` (waiting long-polls answer at once, streams
    end) before the handler that was installed (uvicorn's, which then stops the server); returns
    the function that takes it back, the previous handlers with the last app that stops.

    The server waits for open requests before its lifespan shutdown runs: a long-poll or an
    alarm stream held it for the whole graceful timeout (10 s) and was then cut off without an
    answer. Only in the main thread, and only over a handler that is a function (never over
    SIG_DFL or SIG_IGN); one process-wide handler serves every app, whatever order they stop in.
    """
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    if not _WAITERS:
        for sig in (signal.SIGTERM, signal.SIGINT):
            installed = signal.getsignal(sig)
            if callable(installed) and installed is not _on_exit_signal:
                _PREVIOUS_HANDLERS[sig] = installed
                signal.signal(sig, _on_exit_signal)
    _WAITERS[notifier] = asyncio.get_running_loop()

    def restore() -> None:
        _WAITERS.pop(notifier, None)
        if _WAITERS:
            return
        for sig, installed in list(_PREVIOUS_HANDLERS.items()):
            if signal.getsignal(sig) is _on_exit_signal:  # not if another took it since
                signal.signal(sig, installed)
        _PREVIOUS_HANDLERS.clear()

    return restore


def _runs(lost: tuple[tuple[int, str], ...]) -> list[tuple[int, int, str]]:
    """``(sequence, reason)`` pairs (ascending) -> ``(first, last, reason)`` runs of
    consecutive sequences with the same reason."""
    runs: list[tuple[int, int, str]] = []
    for sequence, reason in lost:
        if runs and runs[-1][1] == sequence - 1 and runs[-1][2] == reason:
            runs[-1] = (runs[-1][0], sequence, reason)
        else:
            runs.append((sequence, sequence, reason))
    return runs


def _record_chunk(metrics: Metrics, report: ChunkReport) -> None:
    """Count and log one committed processing transaction."""
    metrics.events_processed.inc(report.processed)
    metrics.events_lost.inc(len(report.lost))
    metrics.events_excluded.inc(report.excluded)
    for delay_s in report.delays_s:
        metrics.event_delay_seconds.observe(delay_s)
    for note in report.alarm_changes:
        metrics.alarm_changes.labels(kind=note.kind).inc()
    processing_logger.info(
        "processed %d events of %s",
        report.processed,
        report.bridge_id,
        extra={
            "bridge_id": report.bridge_id,
            "events": report.processed,
            "sequence": report.processed_through_sequence,
            "lost": len(report.lost),
            "excluded": report.excluded,
            "alarm_changes": len(report.alarm_changes),
            "max_delay_s": round(max(report.delays_s, default=0.0), 3),
        },
    )
    for first, last, reason in _runs(report.lost):
        # one line per run of consecutive sequences skipped for the same reason (a gap
        # declared lost is one line, however long)
        processing_logger.warning(
            "sequence %d of %s skipped: %s"
            if first == last
            else f"sequences %d to {last} of %s skipped: %s",
            first,
            report.bridge_id,
            reason,
            extra={
                "bridge_id": report.bridge_id,
                "sequence": first,
                "last_sequence": last,
                "reason": reason,
            },
        )
    for note in report.alarm_changes:
        processing_logger.warning(
            "alarm %d %s on %s at event %d",
            note.alarm_id,
            note.kind,
            report.bridge_id,
            note.sequence,
            extra={
                "bridge_id": report.bridge_id,
                "sequence": note.sequence,
                "alarm_id": note.alarm_id,
                "change": note.kind,
                "batch_size": note.batch_size,
                "indicator": note.indicator,
                "chart": note.chart,
                "location_m": round(note.location_m, 2),
                "nearest_pier_m": note.nearest_pier_m,
            },
        )


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the application; the database opens (and is checked) at startup.

    Parameters
    ----------
    settings : Settings, optional
        Configuration; default ``Settings()`` from the environment.
    """
    settings = settings or Settings()
    url = settings.resolved_database_url()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if url.startswith("sqlite:///"):
            from pathlib import Path

            path = Path(url.removeprefix("sqlite:///"))
            if settings.auto_upgrade:
                path.parent.mkdir(parents=True, exist_ok=True)
            elif not path.is_file():  # connecting would leave an empty file (or directory)
                raise migrate.SchemaOutOfDateError(
                    f"no SQLite database at {path}: run `scourwatch db upgrade --db {url}` or "
                    "start with SCOURWATCH_AUTO_UPGRADE=true"
                )
        await anyio.to_thread.run_sync(
            lambda: migrate.ensure_current(url, auto_upgrade=settings.auto_upgrade)
        )
        db: Database = open_database(url)
        metrics: Metrics = app.state.metrics
        notifier = FeedNotifier()

        def _count(report: ChunkReport) -> None:
            _record_chunk(metrics, report)

        processor = Processor(
            db,
            chunk_events=settings.process_chunk_events,
            checkpoint_every_events=settings.checkpoint_every_events,
            gap_timeout_s=settings.gap_timeout_s,
            lease_s=settings.lease_s,
            on_processed=_count,
            on_rebuild=metrics.engine_rebuilds.inc,
        )
        scheduler = Scheduler(
            processor,
            notifier=notifier,
            metrics=metrics,
            sweep_interval_s=settings.sweep_interval_s,
            enabled=settings.background_processing,
        )
        app.state.db = db
        app.state.notifier = notifier
        app.state.processor = processor
        app.state.scheduler = scheduler
        metrics.watch_database(db)
        scheduler.start()
        restore_signals = wake_waiters_on_exit_signals(notifier)
        try:
            yield
        finally:
            restore_signals()
            notifier.close()
            await scheduler.stop()
            metrics.unwatch_database()
            db.dispose()

    app = FastAPI(
        title="scourwatch",
        version=__version__,
        summary="Drive-by scour monitoring of railway bridges: events in, S.I. and alarms out.",
        lifespan=lifespan,
        # a 307 to the path without its slash was built from the Host header (any name a
        # client sent): every path is answered as it is written
        redirect_slashes=False,
    )
    app.state.settings = settings
    app.state.metrics = Metrics()
    install_handlers(app)
    app.include_router(bridges.router)
    app.include_router(events.router)
    app.include_router(alarms.router)
    app.include_router(health.router)
    mount_dashboard(app, settings)
    app.add_middleware(HeadMiddleware)
    app.add_middleware(
        BodyLimitMiddleware,
        limit_bytes=settings.max_other_bytes,
        event_limit_bytes=settings.max_event_bytes,
        bulk_limit_bytes=settings.max_bulk_bytes,
    )
    app.add_middleware(ContentEncodingMiddleware)

    @app.middleware("http")
    async def _observe(request: Any, call_next: Callable[[Any], Awaitable[Any]]) -> Any:
        start = time.perf_counter()
        given = request.headers.get("x-request-id", "")
        request_id = given if _REQUEST_ID.fullmatch(given) else uuid.uuid4().hex
        request.state.request_id = request_id
        try:
            response = await call_next(request)
        except Exception as exc:
            if _client_went_away(exc):  # nobody to answer, nothing to count as a failure
                raise
            # answered here, so that it is counted and carries the id
            response = await unexpected_error(request, exc)
        duration_s = time.perf_counter() - start
        route = request.scope.get("route")
        template = getattr(route, "path", "unmatched")
        status = int(response.status_code)
        m: Metrics = request.app.state.metrics
        # a made-up method would be a new series each (anyone could grow /metrics at will)
        method = request.method if request.method in _METHODS else "other"
        m.requests.labels(method, template, str(status)).inc()
        m.request_seconds.labels(method, template).observe(duration_s)
        path = str(request.url.path)
        if (
            request.method == "POST"
            and status >= 400
            and _INGEST_PATH.fullmatch(path)
            and not getattr(request.state, "ingest_counted", False)
        ):
            m.request_rejected(route="bulk" if path.endswith(":bulk") else "event", status=status)
        response.headers["X-Request-ID"] = request_id
        for name, value in SECURITY_HEADERS.items():
            response.headers.setdefault(name, value)
        access_logger.info(
            "%s %s %d",
            request.method,
            path,
            status,
            extra={
                "request_id": request_id,
                "method": request.method,
                "path": path,
                "route": template,
                "status": status,
                "duration_s": round(duration_s, 6),
                "client": request.client.host if request.client else None,
            },
        )
        return response

    return app


def create_app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory`` (each worker reads ``SCOURWATCH_*`` itself)."""
    return create_app(Settings())
