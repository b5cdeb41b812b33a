"""``scourwatch demo``: the blind test of the paper (§5.2), shortened, end to end on SQLite.

The composition root runs both sides as separate programs, exactly as a user would:

1. a fresh data directory with an SQLite database (``scourwatch db upgrade``, ``token create``);
2. the monitoring service (``scourwatch serve``) on 127.0.0.1;
3. the simulator as the live external party (``scourwatch play``), posting each crossing as it
   is "recorded"; a poller long-polls ``GET /v1/alarms`` and prints alarms as they arrive;
4. the answer key, sealed until now (``scourwatch simulate`` writes it for the same seeded
   scenario), and the score of the service's alarms (``POST /v1/bridges/{id}/score``, the
   ``scourwatch analyze --answer-dir`` semantics).

The run uses only the CLI and the HTTP API. Before anything is wiped or started, the options
are checked with both sides' own rules (the simulator's ``Scenario`` the player will build, the
service's registration rules for the bridge it will register) and the port is probed, so a bad
option is refused with exit status 2 and the data directory is left as it is.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Annotated, Any

import httpx
import typer

BRIDGE_ID = "ntnu-blind"
PRESET = "paper-blind-test"
HOST = "127.0.0.1"

#: the demo's option of each simulator ``Scenario`` field it sets, named in error messages
OPTION_OF_FIELD = {
    "n_events": "--events",
    "baseline_events": "--baseline",
    "onset_sequence": "--onset",
    "severity": "--severity",
    "scour_pier_m": "--pier-m",
    "seed": "--seed",
}


def _exe() -> str:
    found = Path(sys.executable).parent / "scourwatch"
    return str(found) if found.exists() else (shutil.which("scourwatch") or "scourwatch")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _say(message: str) -> None:
    typer.echo(f"[demo {time.strftime('%H:%M:%S')}] {message}")


def _cli(*args: str) -> str:
    proc = subprocess.run([_exe(), *args], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise typer.Exit(_fail(f"`scourwatch {' '.join(args)}` failed:\n{proc.stderr.strip()}"))
    return proc.stdout.strip()


def _fail(message: str) -> int:
    typer.echo(f"demo: {message}", err=True)
    return 1


class _Poller(threading.Thread):
    """Long-polls the alarm feed and prints each change as an operator would see it."""

    def __init__(self, url: str, token: str) -> None:
        super().__init__(daemon=True)
        self.url = url
        self.token = token
        self.stop = threading.Event()
        self.changes: list[dict[str, Any]] = []

    def run(self) -> None:
        cursor = 0
        with httpx.Client(headers={"Authorization": f"Bearer {self.token}"}, timeout=30) as c:
            while not self.stop.is_set():
                try:
                    feed = c.get(f"{self.url}/v1/alarms", params={"after": cursor, "wait_s": 2})
                    feed.raise_for_status()
                except httpx.HTTPError:
                    time.sleep(0.5)
                    continue
                doc = feed.json()
                for change in doc["changes"]:
                    self.changes.append(change)
                    _say(_describe(change))
                cursor = doc["next_cursor"]


def _describe(change: dict[str, Any]) -> str:
    a = change["alarm"]
    labels = a["labels"]
    where = f"{a['location_m']:.0f} m from the bridge start"
    if a.get("nearest_pier_m") is not None:
        where += f" (nearest pier {a['nearest_pier_m']:g} m)"
    what = (
        f"{labels['indicator']} S.I. {a['si']:.3g} > limit {a['limit']:.3g}, "
        f"batches of {labels['batch_size']}, {labels['chart']} chart"
    )
    kind = change["change"].upper()
    return f"ALARM {kind} #{a['id']} at event {change['sequence']}: {what}, {where}"


def _refuse(message: str) -> typer.Exit:
    """Bad options: say what to fix, exit status 2 (before anything is wiped or started)."""
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


class _TerminatedError(Exception):
    """SIGTERM, turned into an exception so that the service and the players are stopped."""


def _on_sigterm(signum: int, frame: Any) -> None:
    raise _TerminatedError


def _check_options(
    *, events: int, baseline: int, onset: int, severity: float, pier_m: float, seed: int
) -> None:
    """Refuse (exit 2, naming the option) what the simulator or the service would refuse later:
    the ``Scenario`` the player and the answer key's writer build from these options, then the
    registration of its bridge (``PUT /v1/bridges/{id}``, what the player sends)."""
    from simulator.cli import build_scenario
    from simulator.dataset import check_setup, manifest
    from simulator.errors import ScenarioError

    given = {
        "--events": events,
        "--baseline": baseline,
        "--onset": onset,
        "--severity": severity,
        "--pier-m": pier_m,
        "--seed": seed,
    }
    try:
        sc = build_scenario(
            preset=PRESET,
            events=events,
            seed=seed,
            onset=onset,
            pier_m=pier_m,
            severity=severity,
            baseline_events=baseline,
            bridge_id=BRIDGE_ID,
        )
        check_setup(sc, workers=1)
    except ScenarioError as exc:
        raise _refuse(_named(exc.field, exc.message, "the simulator", given)) from None
    body = {**manifest(sc)["bridge"], "baseline_events": sc.baseline_events}
    body.pop("id")
    field, message = _registration_problem(body)
    if field is not None:
        raise _refuse(_named(field, message, "the service", given))


def _registration_problem(body: dict[str, Any]) -> tuple[str | None, str]:
    """The field and message of the 422 the service would answer ``PUT /v1/bridges/{id}`` with
    ``body`` (the wire schema, then the engine's settings rules), or ``(None, "")``."""
    from pydantic import ValidationError

    from service.processing import engine_config_kwargs
    from service.schemas import BridgeIn

    try:
        bridge = BridgeIn.model_validate_json(json.dumps(body))
    except ValidationError as exc:
        first = exc.errors()[0]
        return ".".join(str(part) for part in first["loc"]) or "body", str(first["msg"])
    try:
        engine_config_kwargs(
            {"baseline_events": bridge.baseline_events}, geometry=bridge.geometry()
        )
    except (TypeError, ValueError) as exc:
        return getattr(exc, "field", None) or "engine settings", str(exc)
    return None, ""


def _named(field: str, message: str, side: str, given: dict[str, float]) -> str:
    """An error message naming the demo's option for ``field`` and its value (or the field, if
    no option of the demo sets it)."""
    option = OPTION_OF_FIELD.get(field)
    if option is None:
        return f"{side} refuses the demo's scenario: {field}: {message}"
    value = given[option]
    shown = f"{value:g}" if isinstance(value, float) else str(value)
    return f"{option} {shown}: {message} ({side} refuses it as {field})"


def _check_port(port: int) -> None:
    """Refuse (exit 2) a ``--port`` the service could not listen on at 127.0.0.1, probed the
    way ``scourwatch serve`` binds it (``SO_REUSEADDR``) and released at once."""
    where = f"{HOST}:{port}"
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((HOST, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                why = "is already in use (another service listens there)"
            elif exc.errno == errno.EACCES:
                why = "cannot be listened on: permission denied (ports below 1024 need root)"
            else:
                why = f"cannot be listened on: {exc.strerror or exc}"
            raise _refuse(
                f"--port {port}: {where} {why}; stop what listens there, or give another "
                "--port (0: a free one)"
            ) from None


#: the file that marks a directory as the demo's own (made by it, so wiped by the next demo)
DEMO_MARKER = ".scourwatch-demo"

#: what a demo writes into --data-dir: a directory holding only these (and at least the
#: database and tokens.txt) is one an earlier demo, from before the marker, made
DEMO_ENTRIES = frozenset(
    {
        DEMO_MARKER,
        "answer",
        "external-party-copy",
        "scourwatch.db",
        "scourwatch.db-journal",
        "scourwatch.db-shm",
        "scourwatch.db-wal",
        "service.log",
        "tokens.txt",
        ".write-test",
    }
)


def _made_by_a_demo(data_dir: Path) -> bool:
    """Whether ``data_dir`` is empty, or holds what a demo made and nothing else."""
    entries = {p.name for p in data_dir.iterdir()}
    if not entries or (DEMO_MARKER in entries and (data_dir / DEMO_MARKER).is_file()):
        return True
    return entries <= DEMO_ENTRIES and {"scourwatch.db", "tokens.txt"} <= entries


def _fresh_data_dir(data_dir: Path) -> None:
    """Empty ``data_dir`` (an earlier demo's, or an empty directory) or create it, with
    ``answer/`` and the demo's marker, or exit 2 saying why it cannot be.

    A directory that holds anything a demo did not make is refused and left as it is:
    ``--data-dir .`` (or ``""``, or a home directory) had been deleted with all it held."""
    try:
        if data_dir.exists():
            if not data_dir.is_dir():
                raise _refuse(f"--data-dir {data_dir} is a file, not a directory")
            if not _made_by_a_demo(data_dir):
                shown = sorted(p.name for p in data_dir.iterdir() if p.name not in DEMO_ENTRIES)
                listed = ", ".join(shown[:4]) + (", …" if len(shown) > 4 else "")
                raise _refuse(
                    f"--data-dir {data_dir} holds files no demo made ({listed}); the demo "
                    "wipes its --data-dir, so it takes only a new or empty directory or one "
                    "an earlier demo made: give another --data-dir"
                )
            for entry in data_dir.iterdir():  # the directory itself stays (it may be the cwd)
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry)
                else:
                    entry.unlink()
        (data_dir / "answer").mkdir(parents=True)
        (data_dir / DEMO_MARKER).write_text(
            "made by `scourwatch demo`: the next demo with this --data-dir wipes it\n"
        )
        probe = data_dir / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise _refuse(
            f"--data-dir {data_dir}: cannot create it ({exc.strerror or exc}); give a "
            "directory you can write to"
        ) from None


def demo(
    events: Annotated[
        int, typer.Option(min=2, help="Crossings of the shortened blind test.")
    ] = 650,
    baseline: Annotated[int, typer.Option(min=1, help="Events declared healthy.")] = 200,
    onset: Annotated[
        int, typer.Option(min=1, help="First scoured event (sealed in the answer).")
    ] = 400,
    severity: Annotated[
        float, typer.Option(min=0.0, help="Foundation stiffness loss, below 1. [-]")
    ] = 0.30,
    pier_m: Annotated[float, typer.Option(help="Scoured pier from the bridge start. [m]")] = 40.0,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the blind test.")] = 2019,
    data_dir: Annotated[
        Path,
        typer.Option(
            help="Where the database and the answer key go: a new or empty directory, or one "
            "an earlier demo made (wiped first)."
        ),
    ] = Path("data/demo"),
    port: Annotated[int, typer.Option(min=0, max=65535, help="Service port (0: a free one).")] = 0,
) -> None:
    """Run the shortened blind test: service on SQLite, simulator as the live external party,
    alarms as they arrive, then the answer key and the score."""
    started = time.monotonic()
    if not severity < 1.0:
        raise _refuse(f"--severity {severity:g} must be below 1 (a fraction of the stiffness)")
    if baseline >= events:
        raise _refuse(
            f"--baseline {baseline} must be below --events {events}: the baseline is the "
            "healthy start of the crossings, and the rest are monitored"
        )
    _check_options(
        events=events,
        baseline=baseline,
        onset=onset,
        severity=severity,
        pier_m=pier_m,
        seed=seed,
    )
    if port:
        _check_port(port)
    data_dir = data_dir.resolve()
    _fresh_data_dir(data_dir)
    signal.signal(signal.SIGTERM, _on_sigterm)
    db_url = f"sqlite:///{data_dir / 'scourwatch.db'}"
    port = port or _free_port()
    url = f"http://{HOST}:{port}"
    _say(f"data directory {data_dir} (SQLite database scourwatch.db)")
    _cli("db", "upgrade", "--db", db_url)
    admin = _cli("token", "create", "--role", "admin", "--name", "demo-admin", "--db", db_url)
    ingest = _cli("token", "create", "--role", "ingest", "--name", "demo-train", "--db", db_url)
    reader = _cli("token", "create", "--role", "read", "--name", "demo-poller", "--db", db_url)
    (data_dir / "tokens.txt").write_text(f"admin {admin}\ningest {ingest}\nread {reader}\n")
    log = (data_dir / "service.log").open("ab")
    server = subprocess.Popen(
        [_exe(), "serve", "--db", db_url, "--port", str(port)],
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    poller: _Poller | None = None
    children: list[subprocess.Popen[bytes]] = []  # the simulator's two programs
    try:
        _wait_ready(url, server, reader, data_dir / "service.log")
        _say(f"service up at {url}  (API docs {url}/docs, OpenAPI {url}/openapi.json)")
        poller = _Poller(url, reader)
        poller.start()
        scenario = [
            "--scenario", "paper-blind-test", "--events", str(events), "--seed", str(seed),
            "--onset", str(onset), "--pier-m", str(pier_m), "--severity", str(severity),
            "--baseline-events", str(baseline), "--bridge-id", BRIDGE_ID,
        ]  # fmt: skip
        _say(
            f"the external party plays a blind test of {events} crossings "
            f"(first {baseline} declared healthy; scour onset sealed in the answer key)"
        )
        # the sealed envelope: the same seeded scenario's answer key, written aside meanwhile
        sealed = subprocess.Popen(
            [_exe(), "simulate", str(data_dir / "external-party-copy"), "--answer-dir",
             str(data_dir / "answer"), *scenario, "--workers", "1", "--quiet"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )  # fmt: skip
        children.append(sealed)
        player = subprocess.Popen(
            [_exe(), "play", "--url", url, "--token", ingest, "--admin-token", admin,
             *scenario, "--workers", "1", "--quiet"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )  # fmt: skip
        children.append(player)
        _follow(url, reader, events, player)
        if player.wait() != 0:
            raise typer.Exit(_fail("the player failed: " + _stderr(player)))
        status = _wait_processed(url, reader, events)
        ends = status.get("bridge_ends") or {}
        _say(
            f"all {events} events stored and processed; estimated bridge start "
            f"{ends.get('bridge_start_m', float('nan')):.1f} m, end "
            f"{ends.get('bridge_end_m', float('nan')):.1f} m from the recording start"
        )
        time.sleep(2.5)  # let the poller drain the feed
        poller.stop.set()
        if sealed.wait() != 0:
            raise typer.Exit(_fail("writing the answer key failed: " + _stderr(sealed)))
        shutil.rmtree(data_dir / "external-party-copy", ignore_errors=True)
        answer = json.loads((data_dir / "answer" / "answer.json").read_text())
        _say("answer key revealed: " + _answer_line(answer))
        r = httpx.post(
            f"{url}/v1/bridges/{BRIDGE_ID}/score",
            json=answer,
            headers={"Authorization": f"Bearer {reader}"},
            timeout=60,
        )
        r.raise_for_status()
        score = r.json()
        _say("score: " + _score_line(score))
        _say(f"{len(poller.changes)} alarm changes seen by the poller")
    except _TerminatedError:
        typer.echo("demo: terminated; the service and the simulator are stopped", err=True)
        raise typer.Exit(143) from None
    finally:
        if poller is not None:
            poller.stop.set()
        for child in children:
            if child.poll() is None:
                child.terminate()
                try:
                    child.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    child.kill()
        if server.poll() is None:
            os.killpg(server.pid, signal.SIGINT)
            try:
                server.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(server.pid, signal.SIGKILL)
        log.close()
    _say(
        f"done in {time.monotonic() - started:.0f} s. Data: {data_dir} (database, tokens.txt, "
        f"answer/answer.json, service.log). Restart the service with `scourwatch serve --db "
        f"{db_url}` and browse http://127.0.0.1:8000/docs; docs/api.md describes the API."
    )


def _answer_line(answer: dict[str, Any]) -> str:
    """What the answer key says, also for a healthy one (no onset, no pier)."""
    start = f"true bridge start {answer['bridge_start_m']:.1f} m"
    if answer.get("onset_sequence") is None:
        why = f" ({answer['note']})" if answer.get("note") else ""
        return f"no crossing was over a scoured bridge{why}; {start}"
    return (
        f"scour from event {answer['onset_sequence']} at the {answer['pier_position_m']:g} m "
        f"pier, {100 * answer['severity']:.0f} % stiffness loss; {start}"
    )


def _score_line(score: dict[str, Any]) -> str:
    parts = [f"detected={score['detected']}"]
    if score.get("delay_events") is not None:
        parts.append(f"delay={score['delay_events']} events")
    if score.get("location_error_m") is not None:
        parts.append(f"location error={score['location_error_m']:.1f} m")
    parts.append(f"false alarms before onset={score['false_alarms_before_onset']}")
    if score.get("bridge_start_error_m") is not None:
        parts.append(f"bridge start error={score['bridge_start_error_m']:+.2f} m")
    return ", ".join(parts)


def _stderr(proc: subprocess.Popen[bytes]) -> str:
    return (proc.stderr.read().decode(errors="replace") if proc.stderr else "")[-2000:]


def _wait_ready(url: str, server: subprocess.Popen[bytes], token: str, log_path: Path) -> None:
    """Wait until the service started as ``server`` answers at ``url``.

    Only an answer from this service counts: it is ready when ``/readyz`` answers 200 and the
    demo's own token (in its fresh database, known to no other service) is accepted, with
    ``server`` still running. Another process answering at ``url`` is never taken for it; when
    ``server`` exits, the demo stops with the error line of its log (exit status 2 when the
    service refused to start, as ``serve`` does, else 1)."""
    deadline = time.monotonic() + 60
    other: str | None = None  # what answered that is not this service
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise _service_exited(server, log_path)
        try:
            if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                mine = httpx.get(
                    f"{url}/v1/bridges", headers={"Authorization": f"Bearer {token}"}, timeout=5
                )
                if mine.status_code == 200 and server.poll() is None:
                    return
                other = f"HTTP {mine.status_code} to the demo's token"
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    if other is not None:
        raise typer.Exit(
            _fail(
                f"another service answers at {url} ({other}), not the one the demo started; "
                f"see {log_path}"
            )
        )
    raise typer.Exit(_fail(f"the service did not become ready within 60 s; see {log_path}"))


def _service_exited(server: subprocess.Popen[bytes], log_path: Path) -> typer.Exit:
    """The demo's stop when its service exited early: the log's error line (its last line
    beginning with ``error:``, else its last line), exit 2 if the service refused to start."""
    try:
        lines = [ln.strip() for ln in log_path.read_text(errors="replace").splitlines()]
    except OSError:
        lines = []
    lines = [ln for ln in lines if ln]
    errors = [ln for ln in lines if ln.startswith("error:")]
    why = errors[-1] if errors else (lines[-1] if lines else "no output")
    typer.echo(
        f"demo: the service did not start (exit status {server.returncode}): {why} "
        f"(log: {log_path})",
        err=True,
    )
    return typer.Exit(2 if server.returncode == 2 else 1)


def _status(url: str, token: str) -> dict[str, Any] | None:
    try:
        r = httpx.get(
            f"{url}/v1/bridges/{BRIDGE_ID}",
            headers={"Authorization": f"Bearer {token}"},
            timeout=10,
        )
    except httpx.TransportError:
        return None
    return r.json() if r.status_code == 200 else None


def _follow(url: str, token: str, total: int, player: subprocess.Popen[bytes]) -> None:
    last = 0.0
    while player.poll() is None:
        time.sleep(0.5)
        if time.monotonic() - last < 10:
            continue
        last = time.monotonic()
        s = _status(url, token)
        if s is not None:
            _say(
                f"progress: {s['events_stored']}/{total} stored, processed through "
                f"{s['processed_through_sequence']}, baseline {s['baseline_state']}, "
                f"{len(s['open_alarms'])} open alarm(s)"
            )


def _wait_processed(url: str, token: str, total: int) -> dict[str, Any]:
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        s = _status(url, token)
        if s is not None and s["processed_through_sequence"] >= total:
            return s
        time.sleep(0.5)
    raise typer.Exit(_fail("processing did not finish within 300 s"))


def register(app: typer.Typer) -> None:
    """Add ``demo`` to the top-level app."""
    app.command("demo")(demo)
