"""The service's operator commands: ``serve``, ``replay``, ``token`` and ``db``.

``replay`` posts a ``scour-events/1`` dataset directory into a running service over HTTP:
it reads and checks the whole dataset first, registers the bridge from the manifest when it is
not registered yet (a registered bridge is kept as the operator left it, and how it differs from
the manifest is said; ``replace_registration`` overwrites it deliberately), posts every event in
bulk requests (several in flight), retries network errors and 5xx with exponential back-off, and
is resumable (events the server already holds come back as 200 duplicates). Errors no retry can
mend (a URL that is not ``http(s)://host[:port]``, an unsupported protocol) stop it at once.
"""

from __future__ import annotations

import errno
import gzip
import json
import math
import os
import re
import socket
import ssl
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, NoReturn

import httpx
import typer
from alembic.util.exc import CommandError
from sqlalchemy import make_url
from sqlalchemy.exc import DatabaseError, DBAPIError, OperationalError, SQLAlchemyError

from service.auth import ROLES, new_token
from service.cli_paths import creatable_file_problem
from service.config import Settings, SettingsError, settings_from_environment
from service.schemas import BRIDGE_ID_PATTERN, has_control_character
from storage import migrate, repository
from storage.db import UnsupportedDatabaseError, check_database_url, open_database
from storage.models import TOKEN_NAME_CHARS


class ReplayError(RuntimeError):
    """The replay cannot go on (bad dataset, refused token, conflicting events...)."""


def read_manifest(dataset_dir: Path) -> dict[str, Any]:
    """The dataset's manifest (``service.dataset`` when available)."""
    try:
        from service.dataset import read_manifest as _read
    except ImportError:
        path = dataset_dir / "manifest.json"
        try:
            return dict(json.loads(path.read_text(encoding="utf-8")))
        except (OSError, ValueError) as exc:
            raise ReplayError(f"{path}: cannot read the manifest ({exc})") from None
    try:
        return dict(_read(dataset_dir))
    except Exception as exc:  # DatasetError and friends: say what is wrong, no trace
        raise ReplayError(str(exc)) from None


def iter_events(dataset_dir: Path) -> Iterator[dict[str, Any]]:
    """The dataset's events in file order (``service.dataset`` when available)."""
    try:
        from service.dataset import iter_events as _iter
    except ImportError:
        gz = dataset_dir / "events.jsonl.gz"
        path = gz if gz.exists() else dataset_dir / "events.jsonl"
        opener = gzip.open if path.suffix == ".gz" else open
        try:
            with opener(path, "rt", encoding="utf-8") as fh:
                for lineno, line in enumerate(fh, 1):
                    if line.strip():
                        try:
                            yield json.loads(line)
                        except ValueError as exc:
                            raise ReplayError(f"{path}:{lineno}: not JSON ({exc})") from None
        except OSError as exc:
            raise ReplayError(f"{path}: cannot read events ({exc})") from None
        return
    try:
        yield from _iter(dataset_dir)
    except Exception as exc:
        raise ReplayError(str(exc)) from None


def bridge_body(manifest: dict[str, Any]) -> dict[str, Any]:
    """The ``PUT /v1/bridges/{id}`` body of a manifest."""
    b = manifest["bridge"]
    body: dict[str, Any] = {
        "name": b["name"],
        "spans_m": b["spans_m"],
        "pier_positions_m": b["pier_positions_m"],
        "baseline_events": manifest["baseline_events"],
    }
    if b.get("length_m") is not None:
        body["length_m"] = b["length_m"]
    if b.get("bridge_start_m") is not None:
        body["bridge_start_m"] = b["bridge_start_m"]
    return body


#: the fields of a registration that a manifest gives and a replay compares [m, events]
COMPARED_FIELDS = ("spans_m", "pier_positions_m", "length_m", "baseline_events", "bridge_start_m")


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, int | float) and isinstance(b, int | float):
        return math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)
    return bool(a == b)


def registration_differences(registered: dict[str, Any], body: dict[str, Any]) -> list[str]:
    """How a registered bridge (``GET /v1/bridges/{id}``) differs from a manifest's
    :func:`bridge_body`: geometry, ``baseline_events`` and ``bridge_start_m``, each as
    ``"NAME REGISTERED registered, MANIFEST's in the manifest"`` (JSON values)."""
    manifest = {
        **body,
        "length_m": body.get("length_m", float(sum(body["spans_m"]))),
        "bridge_start_m": body.get("bridge_start_m"),
    }
    return [
        f"{name} {json.dumps(registered.get(name))} registered, "
        f"{json.dumps(manifest[name])} in the manifest"
        for name in COMPARED_FIELDS
        if not _same(registered.get(name), manifest[name])
    ]


@dataclass
class ReplayStats:
    """Counts of a replay."""

    bridge_id: str = ""
    #: events in the dataset
    total: int = 0
    stored: int = 0
    duplicates: int = 0
    rejected: list[dict[str, Any]] = field(default_factory=list)
    requests: int = 0
    retries: int = 0
    #: what became of the bridge's registration: "created", "kept" (already registered),
    #: "replaced" (``replace_registration``), "not checked" (a token that may not read it, or
    #: ``register=False``)
    registration: str = "not checked"

    @property
    def posted(self) -> int:
        """Events answered (stored, duplicate or rejected)."""
        return self.stored + self.duplicates + len(self.rejected)


#: transport errors no retry can mend (connect errors, timeouts and the like are retried)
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
    ReplayError
        Naming the URL and what is wrong with it.
    """
    example = "e.g. http://127.0.0.1:8000"
    try:
        parsed = httpx.URL(url)
        port = parsed.port
    except (httpx.InvalidURL, ValueError) as exc:
        raise ReplayError(f"--url {url!r} is malformed ({exc}); {example}") from None
    if parsed.scheme not in ("http", "https"):
        raise ReplayError(f"--url {url!r} must start with http:// or https:// ({example})")
    if not parsed.host:
        raise ReplayError(f"--url {url!r} has no host ({example})")
    if port is not None and not 1 <= port <= 65535:
        raise ReplayError(f"--url {url!r}: port {port} is not in 1-65535")
    if parsed.path not in ("", "/") or parsed.query or parsed.fragment:
        raise ReplayError(
            f"--url {url!r} must be the service's root, without a path, query or fragment "
            f"({example}; the client adds /v1/…)"
        )


#: the longest bridge id the service accepts [characters]
MAX_BRIDGE_ID_CHARS = 64


def check_bridge_id(bridge_id: str) -> None:
    """Refuse a ``--bridge-id`` the service would never accept (it would end in a late 404).

    Raises
    ------
    ReplayError
        Naming the id and the form of one.
    """
    if len(bridge_id) > MAX_BRIDGE_ID_CHARS or not re.fullmatch(BRIDGE_ID_PATTERN, bridge_id):
        raise ReplayError(
            f"--bridge-id {bridge_id!r} is not a bridge id: 1-{MAX_BRIDGE_ID_CHARS} letters, "
            "digits, '.', '_' or '-', starting with a letter or digit"
        )


class _FirstContact:
    """Says once, through ``notice``, that the service's first answer failed and is being
    retried (a refused connection would otherwise show only an empty progress bar for the
    whole retry window); silent once the service has answered."""

    def __init__(self, base: str, retry_for_s: float, notice: Callable[[str], None] | None):
        self._base = base
        self._retry_for_s = retry_for_s
        self._notice = notice
        self._lock = threading.Lock()
        self._over = notice is None

    def answered(self) -> None:
        """The service answered (below 500): later failures are retried silently."""
        self._over = True

    def retrying(self, reason: str) -> None:
        """A request failed for ``reason`` and is about to be retried."""
        with self._lock:
            if self._over or self._notice is None:
                return
            self._over = True
        what = (
            f"{self._base} answered {reason}"
            if reason.startswith("HTTP ")
            else f"cannot reach {self._base} ({reason})"
        )
        self._notice(f"{what}; retrying for up to {self._retry_for_s:g} s (--retry-for)")


def _transport_reason(exc: httpx.TransportError) -> str:
    """A network error in words: ``connection refused`` for ``[Errno 111] Connection refused``."""
    lines = str(exc).strip().splitlines()
    text = re.sub(r"^\[Errno -?\d+\]\s*", "", lines[0]) if lines else ""
    if not text:
        return type(exc).__name__
    return text[:1].lower() + text[1:]


def _request(
    client: httpx.Client,
    method: str,
    url: str,
    *,
    retry_for_s: float,
    stats: ReplayStats,
    lock: threading.Lock,
    contact: _FirstContact | None = None,
    **kwargs: Any,
) -> httpx.Response:
    delay = 0.2
    deadline = time.monotonic() + retry_for_s
    while True:
        try:
            response = client.request(method, url, **kwargs)
            if response.status_code < 500:
                if contact is not None:
                    contact.answered()
                return response
            reason = f"HTTP {response.status_code}"
            words = reason
        except PERMANENT_ERRORS as exc:
            raise ReplayError(
                f"{method} {url}: {type(exc).__name__}: {exc} (not retried)"
            ) from None
        except httpx.TransportError as exc:
            tls = tls_failure(exc)
            if tls is not None:
                raise ReplayError(
                    f"{method} {url}: TLS failed ({tls.reason or tls}; an https:// URL of a "
                    "service that speaks plain HTTP, or a certificate that does not verify; "
                    "not retried)"
                ) from None
            reason = type(exc).__name__
            words = _transport_reason(exc)
        if time.monotonic() > deadline:
            raise ReplayError(f"{method} {url}: still failing after {retry_for_s:g} s ({reason})")
        if contact is not None:
            contact.retrying(words)
        with lock:
            stats.retries += 1
        time.sleep(delay)
        delay = min(delay * 2, 5.0)


#: the most bytes of one bulk request replay sends: the service's default body limit of a bulk
#: POST (a service configured lower answers 413, and the request is split)
BULK_BYTES = int(Settings.model_fields["max_bulk_bytes"].default)


def replay(
    dataset_dir: Path,
    *,
    url: str,
    token: str | None,
    bridge_id: str | None = None,
    concurrency: int = 2,
    batch_events: int = 50,
    retry_for_s: float = 300.0,
    register: bool = True,
    replace_registration: bool = False,
    progress: Callable[[int, int], None] | None = None,
    warn: Callable[[str], None] | None = None,
    notice: Callable[[str], None] | None = None,
) -> ReplayStats:
    """Replay a dataset; see the module docstring. ``progress(done, total)`` is called often;
    ``warn(message)`` is told how a registered bridge that is kept differs from the manifest;
    ``notice(message)`` is told once when the first request to the service fails and is
    retried (``cannot reach URL (connection refused); retrying for up to 300 s``).

    ``register=False`` leaves the registration alone; otherwise an unregistered bridge is
    registered from the manifest and a registered one kept, unless ``replace_registration``
    (then the manifest's registration replaces it: the service refuses that with 409 once
    processing has started)."""
    check_service_url(url)
    if bridge_id is not None:
        check_bridge_id(bridge_id)
    manifest = read_manifest(dataset_dir)
    bid = bridge_id or str(manifest["bridge"]["id"])
    base = url.rstrip("/")
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    stats = ReplayStats(bridge_id=bid)
    lock = threading.Lock()
    contact = _FirstContact(base, retry_for_s, notice)
    timeout = httpx.Timeout(120.0, connect=10.0)
    # the whole dataset is read and checked before the service is touched; each event is
    # serialised once, and a request holds at most batch_events of them and at most the
    # service's default bulk body limit (a 413 splits a request further: post() below)
    total = 0
    chunks: list[list[bytes]] = []
    chunk: list[bytes] = []
    size = 2  # the brackets of the JSON array [bytes]
    for event in iter_events(dataset_dir):
        item = json.dumps(event, separators=(",", ":")).encode()
        total += 1
        if chunk and (len(chunk) >= batch_events or size + 1 + len(item) > BULK_BYTES):
            chunks.append(chunk)
            chunk, size = [], 2
        chunk.append(item)
        size += len(item) + (1 if len(chunk) > 1 else 0)
    if chunk:
        chunks.append(chunk)
    with httpx.Client(headers=headers, timeout=timeout) as client:
        if register:
            _register(
                client,
                f"{base}/v1/bridges/{bid}",
                bid,
                bridge_body(manifest),
                replace=replace_registration,
                warn=warn,
                retry_for_s=retry_for_s,
                stats=stats,
                lock=lock,
                contact=contact,
            )
        stats.total = total
        if progress is not None:
            progress(0, total)

        def post(events: list[bytes]) -> None:
            body = b"[" + b",".join(events) + b"]"
            r = _request(
                client,
                "POST",
                f"{base}/v1/bridges/{bid}/events:bulk",
                content=body,
                headers={"Content-Type": "application/json"},
                retry_for_s=retry_for_s,
                stats=stats,
                lock=lock,
                contact=contact,
            )
            if r.status_code == 413 and len(events) > 1:
                # over a limit the service was configured with (body bytes or events per
                # request): the same events in two requests, in order, nothing stored yet
                half = len(events) // 2
                post(events[:half])
                post(events[half:])
                return
            if r.status_code != 200:
                raise ReplayError(
                    f"POST /v1/bridges/{bid}/events:bulk: HTTP {r.status_code}: {_detail(r)}"
                )
            with lock:
                stats.requests += 1
                results = _json_of(r, f"POST /v1/bridges/{bid}/events:bulk")
                if not isinstance(results, dict) or not isinstance(results.get("results"), list):
                    raise ReplayError(
                        f"POST /v1/bridges/{bid}/events:bulk: the answer has no results list "
                        "(is --url the scourwatch service?)"
                    )
                for item in results["results"]:
                    if item["status"] == 201:
                        stats.stored += 1
                    elif item["status"] == 200:
                        stats.duplicates += 1
                    else:
                        stats.rejected.append(item)
                done = stats.posted
            if progress is not None:
                progress(done, total)

        with ThreadPoolExecutor(max_workers=max(1, concurrency)) as pool:
            pending: set[Future[None]] = set()
            for c in chunks:
                while len(pending) >= max(1, concurrency) * 2:
                    finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in finished:
                        f.result()
                pending.add(pool.submit(post, c))
            for f in pending:
                f.result()
    return stats


def _register(
    client: httpx.Client,
    url: str,
    bid: str,
    body: dict[str, Any],
    *,
    replace: bool,
    warn: Callable[[str], None] | None,
    retry_for_s: float,
    stats: ReplayStats,
    lock: threading.Lock,
    contact: _FirstContact | None = None,
) -> None:
    """Register bridge ``bid`` unless it is registered (or ``replace``); see :func:`replay`."""
    r = _request(
        client, "GET", url, retry_for_s=retry_for_s, stats=stats, lock=lock, contact=contact
    )
    if r.status_code == 403 and not replace:
        return  # e.g. an ingest token, which may neither read nor register: it must exist
    if r.status_code not in (200, 403, 404):
        raise ReplayError(f"GET /v1/bridges/{bid}: HTTP {r.status_code}: {_detail(r)}")
    if r.status_code == 200 and not replace:
        stats.registration = "kept"
        registered = _json_of(r, f"GET /v1/bridges/{bid}")
        if not isinstance(registered, dict):
            raise ReplayError(
                f"GET /v1/bridges/{bid}: HTTP 200 answered with JSON that is not an object (is "
                "--url the scourwatch service?)"
            )
        differences = registration_differences(registered, body)
        if differences and warn is not None:
            warn(
                f"bridge {bid} is already registered and is kept as it is, which differs from "
                f"the manifest: {'; '.join(differences)} (--replace-registration overwrites "
                "the registration with the manifest's)"
            )
        return
    # without --replace-registration the PUT only creates (If-None-Match: *): a bridge another
    # client registered since the GET above is kept, not overwritten (and not called replaced)
    headers = None if replace else {"If-None-Match": "*"}
    r = _request(
        client,
        "PUT",
        url,
        json=body,
        headers=headers,
        retry_for_s=retry_for_s,
        stats=stats,
        lock=lock,
    )
    if r.status_code == 412 and not replace:
        _register(
            client,
            url,
            bid,
            body,
            replace=False,
            retry_for_s=retry_for_s,
            stats=stats,
            lock=lock,
            contact=contact,
            warn=warn,
        )
        return
    if r.status_code == 409:
        raise ReplayError(
            f"PUT /v1/bridges/{bid}: HTTP 409: {_detail(r)} (nothing was replaced and no event "
            "posted; replay without --replace-registration to keep the registration)"
        )
    if r.status_code >= 400:
        raise ReplayError(f"PUT /v1/bridges/{bid}: HTTP {r.status_code}: {_detail(r)}")
    stats.registration = "created" if r.status_code == 201 else "replaced"


def _json_of(response: httpx.Response, what: str) -> Any:
    """The answer's JSON, or a :class:`ReplayError` saying it is not the service's."""
    try:
        return response.json()
    except ValueError:
        kind = response.headers.get("content-type", "no Content-Type")
        raise ReplayError(
            f"{what}: HTTP {response.status_code} answered with {kind}, not JSON (is --url the "
            "scourwatch service?)"
        ) from None


def _detail(response: httpx.Response) -> str:
    try:
        doc = response.json()
    except ValueError:
        return response.text[:200]
    if isinstance(doc, dict):
        return str(doc.get("detail") or doc)
    return str(doc)[:200]


# --- the commands -------------------------------------------------------------------------

_LOOPBACK = {"127.0.0.1", "::1", "localhost"}

#: the smallest SQLite database file: one page of the smallest page size [bytes]
SQLITE_MIN_FILE_BYTES = 512

#: most ``serve --workers`` per CPU core
MAX_WORKERS_PER_CORE = 4

#: how long uvicorn's supervisor waits for a worker's answer to its health ping before it
#: kills the worker (uvicorn's default is 5) [s]
WORKER_HEALTHCHECK_S = 30


def _settings() -> Settings:
    """The environment's settings, or exit 2 naming the bad ``SCOURWATCH_*`` variable."""
    try:
        return settings_from_environment()
    except SettingsError as exc:
        _fail(str(exc))


def _db_url(db: str | None) -> str:
    """The database URL of a command (``--db`` or the settings), refused if unsupported."""
    settings = _settings()
    url = db or settings.resolved_database_url()
    try:
        check_database_url(url)
    except UnsupportedDatabaseError as exc:
        _fail(str(exc))
    return url


def _reason(exc: BaseException) -> str:
    """The driver's one-line reason of a database error."""
    orig = getattr(exc, "orig", None) or exc
    lines = [line.strip() for line in str(orig).splitlines() if line.strip()]
    return lines[0] if lines else type(orig).__name__


@contextmanager
def _database_errors(url: str, *, doing: str) -> Iterator[None]:
    """Database failures as a message naming the URL (password masked), never a traceback."""
    try:
        yield
    except SQLAlchemyError as exc:
        _fail(f"{doing} failed on the database {_redact(url)}: {_reason(exc)}")


def _current_revision(url: str) -> str | None:
    """The schema revision at ``url``; an unreachable database stops the command."""
    try:
        return migrate.current_revision(url)
    except (DBAPIError, SQLAlchemyError) as exc:
        _fail(f"could not reach the database {_redact(url)}: {_reason(exc)}{_sqlite_hint(url)}")


def _sqlite_write_problem(url: str) -> tuple[Path, str] | None:
    """An SQLite database's file and what prevents writing it or its directory (WAL mode
    keeps ``-wal`` and ``-shm`` files beside the database, even for reading); None when
    nothing does, or for other databases."""
    path = _sqlite_file(url)
    problem = None if path is None else creatable_file_problem(path)
    return None if path is None or problem is None else (path, problem)


def _sqlite_hint(url: str) -> str:
    """Why SQLite may not open a file it can see, for an error message ("" if no reason)."""
    found = _sqlite_write_problem(url)
    if found is None:
        return ""
    return (
        f" ({found[1]}: SQLite writes the -wal and -shm files beside the database, even to read it)"
    )


def _require_writable(url: str) -> None:
    """Stop when the service could not write an existing SQLite database: it would start,
    answer ready, and then refuse every write with a 503 that clients retry for ever."""
    found = _sqlite_write_problem(url)
    if found is not None:
        path, problem = found
        _fail(f"cannot write the SQLite database {path}: {problem}; the service stores every event")


def _require_current(url: str, *, auto_upgrade: bool = False) -> None:
    """Stop unless the schema at ``url`` is at the head revision (or upgrade it)."""
    _current_revision(url)  # reachable?
    try:
        with _database_errors(url, doing="the migration"):
            migrate.ensure_current(url, auto_upgrade=auto_upgrade)
    except migrate.SchemaOutOfDateError as exc:
        _fail(str(exc))


def _migrate(url: str, revision: str, *, direction: str, discard_data: bool = False) -> None:
    """``migrate.upgrade`` or ``downgrade`` with messages for unknown revisions, data a
    downgrade would delete, and failures."""
    too_new = migrate.too_new_message(_current_revision(url))  # reachable?
    if too_new is not None:
        _fail(too_new)
    known = ", ".join(migrate.known_revisions())
    try:
        with _database_errors(url, doing=f"db {direction} {revision}"):
            if direction == "upgrade":
                migrate.upgrade(url, revision)
            else:
                migrate.downgrade(url, revision, discard_data=discard_data)
    except migrate.DataLossError as exc:
        _fail(
            f"db downgrade {revision} would delete {'; and '.join(exc.losses)}. Nothing was "
            "changed: back the database up first, then pass --discard-data to go ahead"
        )
    except CommandError as exc:
        if "Can't locate revision" in str(exc):
            _fail(f"unknown revision {revision!r}; the known revisions are {known} (or head, base)")
        _fail(f"db {direction} {revision}: {exc} (known revisions: {known}, head, base)")


def _ensure_parent(url: str) -> None:
    """Create the directory of an SQLite database file, or stop naming what prevents it (a
    directory on the way that is a file, one that is not writable) before anything is made."""
    path = _sqlite_file(url)
    if path is None:
        return
    problem = creatable_file_problem(path)
    if problem is None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            problem = f"cannot create the directory {path.parent}: {exc.strerror or exc}"
    if problem is not None:
        _fail(f"cannot create or open the SQLite database {path}: {problem}")


def _sqlite_file(url: str) -> Path | None:
    """The file of an SQLite URL (None for other databases and in-memory SQLite)."""
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite" or parsed.database in (None, "", ":memory:"):
        return None
    if parsed.database.startswith("file:"):  # a URI filename: SQLite's to interpret
        return None
    return Path(parsed.database)


def _require_existing(url: str) -> None:
    """Stop, without creating it, when an SQLite database file does not exist (SQLite would
    create an empty one on connecting: a typo in the path must not leave files behind)."""
    path = _sqlite_file(url)
    if path is not None and not path.exists():
        _fail(
            f"no SQLite database at {path}; check the path, or create it with "
            f"`scourwatch db upgrade --db {url}`"
        )
    if path is not None and path.is_file():
        # SQLite takes a file shorter than its header for an empty database and writes one
        # over it on connecting: `token list` had turned a 1-byte file into a 4 KiB database
        size = path.stat().st_size
        if size == 0:
            _fail(
                f"{path} is an empty file, not a scourwatch database: check the path, or "
                f"create the schema in it with `scourwatch db upgrade --db {url}`"
            )
        if size < SQLITE_MIN_FILE_BYTES:
            _fail(
                f"{path} is not an SQLite database ({size} bytes, shorter than one database "
                f"page): check the path (nothing was changed)"
            )


def _fail(message: str) -> NoReturn:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


DbOption = Annotated[
    str | None,
    typer.Option(
        "--db",
        help="Database URL (sqlite:///path or postgresql+psycopg://…); "
        "default SCOURWATCH_DATABASE_URL or sqlite under SCOURWATCH_DATA_DIR.",
    ),
]


def serve(
    db: DbOption = None,
    host: Annotated[str, typer.Option(help="Bind address.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=1, max=65535, help="TCP port (1-65535).")] = 8000,
    workers: Annotated[
        int, typer.Option(min=1, help="uvicorn worker processes (at most 4 per CPU core).")
    ] = 1,
    upgrade: Annotated[
        bool | None,
        typer.Option(
            "--upgrade/--no-upgrade",
            help="Apply pending migrations first, creating an SQLite file that does not exist "
            "(default: SCOURWATCH_AUTO_UPGRADE, false).",
        ),
    ] = None,
    log_level: Annotated[
        str,
        typer.Option(
            help="Log level (debug, info, warning, error): info adds a line per request and "
            "per processing transaction."
        ),
    ] = "warning",
    log_format: Annotated[
        str | None,
        typer.Option(
            "--log-format",
            help="text (default) or json: one JSON object per line on stderr "
            "(default: SCOURWATCH_LOG_FORMAT).",
        ),
    ] = None,
) -> None:
    """Run the monitoring service (HTTP API and background processing)."""
    import logging

    import uvicorn

    from service.logs import LOG_FORMATS, JsonFormatter, logging_config

    fmt = log_format or _settings().log_format
    if fmt not in LOG_FORMATS:
        _fail(f"--log-format must be one of {', '.join(LOG_FORMATS)}, not {fmt!r}")
    if log_level.lower() not in ("critical", "error", "warning", "info", "debug", "trace"):
        _fail(f"--log-level must be debug, info, warning or error, not {log_level!r}")
    cores = os.cpu_count() or 1
    if workers > MAX_WORKERS_PER_CORE * cores:
        # uvicorn spawns them all, with no bound of its own: 100000 had loaded a 2-core host to
        # 320 and could only be stopped with SIGKILL
        _fail(
            f"--workers {workers} on {cores} cores: at most {MAX_WORKERS_PER_CORE * cores} "
            f"({MAX_WORKERS_PER_CORE} per core; each worker holds its own engines, and the "
            "database serialises what they write)"
        )
    if not host.strip():
        # '' had bound every interface (and was printed as http://:PORT)
        _fail("--host is empty: give an address (127.0.0.1, or 0.0.0.0 for every interface)")
    url = _db_url(db)
    auto_upgrade = _settings().auto_upgrade if upgrade is None else upgrade
    if auto_upgrade:
        _ensure_parent(url)
    else:
        _require_existing(url)
        _require_writable(url)
    _require_current(url, auto_upgrade=auto_upgrade)
    database = open_database(url)
    try:
        with _database_errors(url, doing="counting the tokens"), database.read() as session:
            n_tokens = repository.count_tokens(session=session, include_revoked=True)
            n_live = repository.count_tokens(session=session)
    finally:
        database.dispose()
    if n_tokens and not n_live:
        typer.echo(
            "scourwatch: warning: every token is revoked, so no request can authenticate "
            "(the service stays closed); create one with `scourwatch token create --role admin`",
            err=True,
        )
    if n_tokens == 0 and host not in _LOOPBACK:
        _fail(
            f"no token is configured, so the service only listens on loopback (not {host}); "
            "create one with `scourwatch token create --role admin`"
        )
    _check_address(host, port)
    os.environ["SCOURWATCH_DATABASE_URL"] = url
    os.environ["SCOURWATCH_AUTO_UPGRADE"] = "false"
    os.environ["SCOURWATCH_LOG_FORMAT"] = fmt
    message = f"scourwatch: serving {_redact(url)} on http://{host}:{port} ({workers} worker(s))"
    if fmt == "json":
        record = logging.LogRecord(
            "scourwatch.service", logging.INFO, __file__, 0, message, (), None
        )
        record.__dict__.update(
            {"database": _redact(url), "host": host, "port": port, "workers": workers}
        )
        typer.echo(JsonFormatter().format(record))
    else:
        typer.echo(message)
    uvicorn.run(
        "service.app:create_app_from_env",
        factory=True,
        host=host,
        port=port,
        workers=workers,
        log_level=log_level.lower(),
        log_config=logging_config(fmt, log_level.lower()),
        access_log=False,
        timeout_graceful_shutdown=10,
        # a worker answers the supervisor's ping from a thread, which needs the GIL while the
        # engine computes a baseline: uvicorn's 5 s had killed busy workers on a loaded host
        timeout_worker_healthcheck=WORKER_HEALTHCHECK_S,
    )


def _check_address(host: str, port: int) -> None:
    """Stop, before anything is printed or served, when ``host:port`` cannot be listened on
    (already in use, not an address of this machine, a privileged port): bound here and
    released at once the way uvicorn binds it, so uvicorn's own bind then succeeds."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    where = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except socket.gaierror as exc:
            _fail(f"--host {host!r} is not a known host name or address ({exc.strerror})")
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                _fail(
                    f"{where} is already in use (another `scourwatch serve`?); stop what listens "
                    "there or pick another --port"
                )
            if exc.errno == errno.EADDRNOTAVAIL:
                _fail(f"cannot listen on {where}: {host} is not an address of this machine")
            if exc.errno == errno.EACCES:
                _fail(f"cannot listen on {where}: permission denied (ports below 1024 need root)")
            _fail(f"cannot listen on {where}: {exc.strerror or exc}")


def _redact(url: str) -> str:
    """``url`` with its password masked: the one before the host and any given as a query
    parameter (``?password=…``, ``sslpassword=…``, which libpq also reads)."""
    try:
        parsed = make_url(url)
        secret = {k: "***" for k in parsed.query if "password" in k.lower()}
        if secret:
            parsed = parsed.update_query_dict(secret)
        return parsed.render_as_string(hide_password=True).replace("%2A%2A%2A", "***")
    except Exception:
        return "(database)"


def replay_command(
    dataset_dir: Annotated[Path, typer.Argument(help="scour-events/1 dataset directory.")],
    url: Annotated[str, typer.Option(help="Service base URL.")] = "http://127.0.0.1:8000",
    token: Annotated[
        str | None, typer.Option(envvar="SCOURWATCH_TOKEN", help="Bearer token (admin or ingest).")
    ] = None,
    bridge_id: Annotated[
        str | None, typer.Option("--bridge-id", help="Bridge id (default: the manifest's).")
    ] = None,
    replace_registration: Annotated[
        bool,
        typer.Option(
            "--replace-registration",
            help="Overwrite the bridge's registration with the manifest's (geometry, "
            "baseline_events, bridge_start_m; engine settings back to their defaults) even when "
            "it is registered already. Without it a registered bridge is kept as it is, and how "
            "it differs from the manifest is said on stderr. The service refuses a change (409) "
            "once processing has started. Needs an admin token.",
        ),
    ] = False,
    concurrency: Annotated[int, typer.Option(min=1, help="Requests in flight.")] = 2,
    batch: Annotated[
        int,
        typer.Option(
            min=1, help="Most events per bulk request (also at most 128 MiB; a 413 splits it)."
        ),
    ] = 50,
    retry_for: Annotated[
        float, typer.Option(min=0.0, help="Keep retrying network errors/5xx this long. [s]")
    ] = 300.0,
    quiet: Annotated[
        bool, typer.Option("--quiet", help="No progress bar and no summary (errors only).")
    ] = False,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print one JSON summary object on stdout at the end.")
    ] = False,
) -> None:
    """Post a dataset to a running service (bulk, resumable, with a progress bar on stderr).

    The bridge is registered from the manifest when it is not registered yet (admin token); a
    registered bridge keeps its registration unless --replace-registration.

    Exit status 0 when every event is stored or already held, 1 when some were rejected, 2
    when the replay could not go on.
    """
    from service.progress import progress_bar

    if not dataset_dir.is_dir():
        _fail(f"{dataset_dir} is not a dataset directory (manifest.json + events.jsonl[.gz])")
    try:
        check_service_url(url)
        if bridge_id is not None:
            check_bridge_id(bridge_id)
    except ReplayError as exc:
        _fail(str(exc))
    started = time.perf_counter()
    with progress_bar("replaying", quiet=quiet) as bar:
        try:
            stats = replay(
                dataset_dir,
                url=url,
                token=token,
                bridge_id=bridge_id,
                concurrency=concurrency,
                batch_events=batch,
                retry_for_s=retry_for,
                replace_registration=replace_registration,
                progress=bar.update,
                warn=lambda message: typer.echo(f"warning: {message}", err=True),
                notice=None if quiet else lambda message: typer.echo(message, err=True),
            )
        except ReplayError as exc:
            _fail(str(exc))
    seconds = time.perf_counter() - started
    if json_out:
        typer.echo(json.dumps(replay_summary(stats, dataset_dir=dataset_dir, seconds=seconds)))
    elif not quiet:
        typer.echo(
            f"replay: {stats.stored} stored, {stats.duplicates} already stored, "
            f"{len(stats.rejected)} rejected, {stats.retries} retries "
            f"({stats.posted} events in {seconds:.1f} s)"
        )
    if not json_out:
        for item in stats.rejected[:10]:
            typer.echo(
                f"  rejected {item.get('event_id')}: {item.get('status')} {item.get('detail')}",
                err=True,
            )
    if stats.rejected:
        raise typer.Exit(1)


#: rejected events listed in the ``--json`` summary (the count is always complete)
SUMMARY_REJECTED_EVENTS = 20


def replay_summary(stats: ReplayStats, *, dataset_dir: Path, seconds: float) -> dict[str, Any]:
    """The ``scourwatch replay --json`` object.

    ``events`` in the dataset; ``posted`` answered by the service: ``stored`` (new) +
    ``duplicates`` (already held) = ``accepted``, plus ``rejected``; ``requests`` bulk requests,
    ``retries`` after network errors or 5xx; ``seconds`` wall time [s], ``events_per_s``;
    ``registration`` what became of the bridge's registration (``created``, ``kept``,
    ``replaced`` or ``not checked``).
    """
    return {
        "dataset": str(dataset_dir),
        "bridge_id": stats.bridge_id,
        "registration": stats.registration,
        "events": stats.total,
        "posted": stats.posted,
        "stored": stats.stored,
        "duplicates": stats.duplicates,
        "accepted": stats.stored + stats.duplicates,
        "rejected": len(stats.rejected),
        "requests": stats.requests,
        "retries": stats.retries,
        "seconds": round(seconds, 3),
        "events_per_s": round(stats.posted / seconds, 1) if seconds > 0 else None,
        "rejected_events": [
            {k: item.get(k) for k in ("event_id", "sequence", "status", "detail")}
            for item in stats.rejected[:SUMMARY_REJECTED_EVENTS]
        ],
    }


token_app = typer.Typer(help="Bearer tokens (stored hashed).", no_args_is_help=True)


#: the least length of a token supplied with ``token create --from-env`` [characters]
MIN_SUPPLIED_TOKEN_CHARS = 32


def _is_text(value: str) -> bool:
    """Whether ``value`` encodes as UTF-8 (an argument or variable of bytes that are not UTF-8
    arrives as lone surrogates)."""
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _supplied_token(variable: str) -> str:
    """The token in environment variable ``variable``, refused unless it looks random enough."""
    token = os.environ.get(variable, "")
    if not token:
        _fail(f"--from-env {variable}: the environment variable {variable} is not set or empty")
    if not _is_text(token):
        _fail(f"--from-env {variable}: the token is not valid UTF-8 text")
    if len(token) < MIN_SUPPLIED_TOKEN_CHARS or any(c.isspace() for c in token):
        _fail(
            f"--from-env {variable}: a token must be at least {MIN_SUPPLIED_TOKEN_CHARS} "
            "characters without spaces (e.g. python -c 'import secrets; "
            "print(secrets.token_urlsafe(32))')"
        )
    return token


@token_app.command("create")
def token_create(
    role: Annotated[str, typer.Option(help="ingest | read | admin")],
    name: Annotated[str, typer.Option(help="Who or what holds the token.")] = "",
    from_env: Annotated[
        str | None,
        typer.Option(
            "--from-env",
            metavar="VARIABLE",
            help="Store the token held in this environment variable instead of a new random "
            "one (at least 32 characters; for deployments that hand out secrets, e.g. docker "
            "compose). It prints the id it is stored as, never the token; storing it again "
            "with the same role is a no-op.",
        ),
    ] = None,
    db: DbOption = None,
) -> None:
    """Create a token and print it once (only its SHA-256 is stored)."""
    if role not in ROLES:
        _fail(f"--role must be one of {', '.join(ROLES)}, not {role!r}")
    if not _is_text(name):
        _fail("--name is not valid UTF-8 text")
    if has_control_character(name):
        _fail("--name holds a control character: give a plain name (it is listed by token list)")
    if len(name) > TOKEN_NAME_CHARS:
        _fail(f"--name has {len(name)} characters; at most {TOKEN_NAME_CHARS} are stored")
    token = new_token() if from_env is None else _supplied_token(from_env)
    url = _db_url(db)
    _require_existing(url)
    _require_current(url)
    database = open_database(url)
    try:
        with _database_errors(url, doing="token create"), database.write() as session:
            existing = repository.token_row(session=session, token=token)
            if existing is not None:
                if existing.revoked_at is not None:
                    _fail(f"--from-env {from_env}: that token (id {existing.id}) was revoked")
                if existing.role != role:
                    _fail(
                        f"--from-env {from_env}: that token is already stored with role "
                        f"{existing.role} (id {existing.id}); revoke it or use another one"
                    )
                stored, created = int(existing.id), False
            else:
                row = repository.add_token(
                    session=session, token=token, role=role, name=name or role
                )
                stored, created = int(row.id), True
    finally:
        database.dispose()
    if from_env is None:
        typer.echo(token)
    elif created:
        typer.echo(f"stored the token of {from_env} as id {stored} (role {role})")
    else:
        typer.echo(f"the token of {from_env} is already stored as id {stored} (role {role})")


@token_app.command("list")
def token_list(db: DbOption = None) -> None:
    """List tokens (id, role, name; never the token)."""
    url = _db_url(db)
    _require_existing(url)
    _require_current(url)
    database = open_database(url)
    try:
        with _database_errors(url, doing="token list"), database.read() as session:
            for t in repository.list_tokens(session=session):
                state = "revoked" if t.revoked_at else "active"
                typer.echo(f"{t.id}\t{t.role}\t{state}\t{t.name}")
    finally:
        database.dispose()


@token_app.command("revoke")
def token_revoke(
    token_id: Annotated[int, typer.Argument(help="Token id (see `token list`).")],
    db: DbOption = None,
) -> None:
    """Revoke a token."""
    url = _db_url(db)
    _require_existing(url)
    _require_current(url)
    if not 1 <= token_id <= MAX_TOKEN_ID:  # no such id is ever stored (nor storable)
        _fail(f"no active token with id {token_id}")
    database = open_database(url)
    try:
        with _database_errors(url, doing="token revoke"), database.write() as session:
            if not repository.revoke_token(session=session, token_id=token_id):
                _fail(f"no active token with id {token_id}")
    finally:
        database.dispose()
    typer.echo(f"revoked token {token_id}")


#: the largest token id the databases can hold (a 64-bit signed integer)
MAX_TOKEN_ID = 2**63 - 1


db_app = typer.Typer(help="Database schema migrations and checks.", no_args_is_help=True)


@db_app.command("upgrade")
def db_upgrade(
    db: DbOption = None,
    revision: Annotated[
        str, typer.Option(help="Target revision (e.g. 0001; default the newest).")
    ] = "head",
) -> None:
    """Apply migrations (SQLite and PostgreSQL)."""
    url = _db_url(db)
    if not migrate.is_known_revision(revision):
        # before connecting: SQLite would create an empty file for a migration never applied
        known = ", ".join(migrate.known_revisions())
        if not revision.strip():
            _fail(f"--revision is empty; give one of {known}, head or base (the default: head)")
        _fail(f"unknown revision {revision!r}; the known revisions are {known} (or head, base)")
    _ensure_parent(url)
    revision = _absolute_revision(url, revision)
    _refuse_an_upgrade_backwards(url, revision)
    _migrate(url, revision, direction="upgrade")
    typer.echo(f"database {_redact(url)} at revision {_current_revision(url) or 'base (empty)'}")


def _absolute_revision(url: str, revision: str) -> str:
    """``revision`` as an id or ``base`` (:func:`storage.migrate.absolute_revision`, steps such
    as ``head-1`` or ``+1`` taken from the database's revision), or stop saying why: Alembic
    had raised an AssertionError for a step beyond the newest (``head+1``) and done nothing,
    with exit 0, for ``head-1``."""
    current = _current_revision(url)  # reachable?
    too_new = migrate.too_new_message(current)
    if too_new is not None:
        _fail(too_new)
    try:
        return migrate.absolute_revision(revision, current)
    except ValueError as exc:
        _fail(str(exc))


def _refuse_an_upgrade_backwards(url: str, revision: str) -> None:
    """Stop when the database is already past ``revision``, an id or ``base``
    (``db upgrade`` never goes back, and Alembic would do nothing and exit 0)."""
    known = migrate.known_revisions()  # oldest first: the migrations are one line
    target = -1 if revision == "base" else known.index(revision)
    current = _current_revision(url)
    if current not in known or known.index(current) <= target:
        return  # at or before the target, or too new (said by _migrate)
    _fail(
        f"the database {_redact(url)} is at revision {current}, already past {revision}: "
        f"nothing was changed (db upgrade never goes back; `scourwatch db downgrade {revision}` "
        "does, and may need --discard-data)"
    )


@db_app.command("downgrade")
def db_downgrade(
    revision: Annotated[
        str, typer.Argument(help="Target revision (e.g. 0001; base drops every table).")
    ],
    db: DbOption = None,
    discard_data: Annotated[
        bool,
        typer.Option(
            "--discard-data",
            help="Go ahead although the downgrade deletes stored data (refused otherwise).",
        ),
    ] = False,
) -> None:
    """Revert migrations. A downgrade that would delete stored data (every table for base;
    the given bridge starts for 0001; for 0002, results computed with out_of_range_speeds
    exclude, or a baseline being collected with include) is refused unless --discard-data."""
    url = _db_url(db)
    _require_existing(url)
    revision = _absolute_revision(url, revision)
    known = migrate.known_revisions()
    current = _current_revision(url)
    if revision != "base" and (current is None or known.index(revision) > known.index(current)):
        _fail(
            f"the database {_redact(url)} is at revision {current or 'base'}, before "
            f"{revision}: nothing was changed (db downgrade never goes forward; "
            f"`scourwatch db upgrade --revision {revision}` does)"
        )
    _migrate(url, revision, direction="downgrade", discard_data=discard_data)
    typer.echo(f"database {_redact(url)} at revision {_current_revision(url) or 'base (empty)'}")


@db_app.command("current")
def db_current(db: DbOption = None) -> None:
    """Print the schema revision and whether it is current."""
    url = _db_url(db)
    _require_existing(url)
    current = _current_revision(url)
    head = migrate.head_revision()
    too_new = migrate.too_new_message(current)
    state = "ok" if current == head else "OUT OF DATE" if too_new is None else "NEWER"
    typer.echo(f"current {current or 'none'}, head {head}: {state}")
    if too_new is not None:
        typer.echo(too_new, err=True)
    if current != head:
        raise typer.Exit(1)


@db_app.command("check")
def db_check(db: DbOption = None) -> None:
    """Integrity check (SQLite ``PRAGMA integrity_check``) and processing consistency.

    Exit status 1 when the integrity check fails or the schema is not at the newest revision
    (the per-bridge counts need it: run ``scourwatch db upgrade``).
    """
    url = _db_url(db)
    _require_existing(url)
    head = migrate.head_revision()
    database = open_database(url)
    ok = True
    try:
        if database.is_sqlite:
            # first, and on the read engine: a damaged file is a failed check (exit 1), not an
            # unreachable database, and the check does not hold the writers' lock
            result = _sqlite_integrity(database, url)
            typer.echo(f"integrity_check: {result}")
            ok = result == "ok"
            if not ok:
                typer.echo(
                    "error: the database file is damaged: stop the service and restore it from "
                    "a backup (docs/operations.md, Backup and restore)",
                    err=True,
                )
                raise typer.Exit(1)
        current = _current_revision(url)
        too_new = migrate.too_new_message(current)
        if too_new is not None:
            typer.echo(too_new, err=True)
            raise typer.Exit(1)
        if current != head:
            typer.echo(
                f"the schema is at revision {current or 'none (empty database)'}, the service "
                f"needs {head}: run `scourwatch db upgrade --db URL`, then check again",
                err=True,
            )
            raise typer.Exit(1)
        with _database_errors(url, doing="db check"), database.read() as session:
            for bridge in repository.list_bridges(session=session):
                proc = repository.get_processing(session=session, bridge_id=bridge.id)
                n = repository.count_events(session=session, bridge_id=bridge.id)
                typer.echo(
                    f"bridge {bridge.id}: {n} events stored, processed through "
                    f"{proc.processed_through_sequence if proc else 0}"
                )
    finally:
        database.dispose()
    if not ok:
        raise typer.Exit(1)


def _sqlite_integrity(database: Any, url: str) -> str:
    """``PRAGMA integrity_check``'s answer ("ok" or the problems found); a file SQLite cannot
    read as a database at all answers with SQLite's reason."""
    try:
        with database.read_engine.connect() as conn:
            result = conn.exec_driver_sql("PRAGMA integrity_check").scalar()
            conn.rollback()
    except OperationalError as exc:  # locked, unreadable: not a verdict on the file
        _fail(f"PRAGMA integrity_check failed on the database {_redact(url)}: {_reason(exc)}")
    except DatabaseError as exc:  # "database disk image is malformed", "file is not a database"
        return f"failed: {_reason(exc)}"
    return str(result)


def register(app: typer.Typer) -> None:
    """Add ``serve``, ``replay``, ``token`` and ``db`` to the service's CLI."""
    app.command("serve")(serve)
    app.command("replay")(replay_command)
    app.add_typer(token_app, name="token")
    app.add_typer(db_app, name="db")
