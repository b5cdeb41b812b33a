"""The dashboard's one-line bridge state says whether the bridge ends were given (a registered
``bridge_start_m``) or estimated, and why processing is halted. ``dashboard.js`` runs in Node
with a stub DOM (no browser needed) on documents shaped like ``GET /v1/bridges/{id}``."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

JS = Path(__file__).resolve().parents[3] / "service" / "dashboard" / "static" / "dashboard.js"
NODE = shutil.which("node")

#: dashboard.js in a sandbox whose DOM is stubs (no page: nothing starts but the helpers)
RUNNER = r"""
const vm = require("vm");
const fs = require("fs");
const stub = () => ({ addEventListener() {}, dataset: {}, textContent: "" });
const sandbox = { document: { body: { dataset: {} }, getElementById: stub },
                  window: {}, console: console, location: {}, fetch: async () => null };
vm.createContext(sandbox);
vm.runInContext(fs.readFileSync(process.argv[process.argv.length - 1], "utf8"), sandbox);
const docs = JSON.parse(fs.readFileSync(0, "utf8"));
const sw = sandbox.window.scourwatch;
process.stdout.write(JSON.stringify(docs.map(d => d.verdict_of
  ? sw.verdictOf(d.verdict_of.doc, d.verdict_of.open, d.verdict_of.piers)
  : sw.bridgeStateText(d))));
"""


def _run_js(docs: list[dict[str, Any]]) -> list[Any]:
    """``bridgeStateText(doc)`` of dashboard.js for each bridge status document, or
    ``verdictOf(doc, open, piers)`` for an entry ``{"verdict_of": {"doc", "open", "piers"}}``."""
    if NODE is None:
        pytest.skip("node is not installed: the dashboard's text helpers are not tested")
    proc = subprocess.run(
        [NODE, "-e", RUNNER, str(JS)],
        input=json.dumps(docs),
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    out: list[Any] = json.loads(proc.stdout)
    return out


def bridge_state_texts(docs: list[dict[str, Any]]) -> list[str]:
    """``bridgeStateText(doc)`` of dashboard.js for each bridge status document."""
    texts: list[str] = _run_js(docs)
    return texts


def _doc(**changes: Any) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "events_stored": 30,
        "processed_through_sequence": 30,
        "events_processed": 30,
        "bridge_start_m": None,
        "bridge_ends_method": "estimated",
        "bridge_ends": None,
        "lost_sequences": [],
        "last_error": None,
    }
    doc.update(changes)
    return doc


def test_given_and_estimated_bridge_ends() -> None:
    given, estimated, pending, collecting, halted = bridge_state_texts(
        [
            _doc(
                bridge_start_m=60.0,
                bridge_ends_method="given",
                bridge_ends={"bridge_start_m": 60.0, "bridge_end_m": 180.0, "method": "given"},
            ),
            _doc(
                bridge_ends={
                    "bridge_start_m": 62.52,
                    "bridge_end_m": 182.52,
                    "method": "estimated",
                },
                lost_sequences=[{"sequence": 3, "reason": "gap timeout"}],
            ),
            _doc(
                processed_through_sequence=4,
                events_processed=4,
                bridge_start_m=60.0,
                bridge_ends_method="given",
            ),
            _doc(processed_through_sequence=4, events_processed=4),
            _doc(bridge_start_m=900.0, last_error="processing halted at sequence 10: …"),
        ]
    )
    assert given == (
        "30 events stored, 30 processed; bridge given from 60.0 m to 180.0 m after the "
        "recording start"
    )
    assert estimated == (
        "30 events stored, 30 processed; bridge estimated from 62.5 m to 182.5 m after the "
        "recording start; 1 sequences lost"
    )
    assert pending == (
        "30 events stored, 4 processed; bridge start given at 60.0 m after the recording start"
    )
    assert collecting == "30 events stored, 4 processed"
    assert halted.endswith("; processing halted at sequence 10: …")


def test_charts_that_can_never_alarm_are_stated() -> None:
    one, two, older = bridge_state_texts(
        [
            _doc(charts_that_cannot_alarm=["improved/5/moving"]),
            _doc(charts_that_cannot_alarm=["improved/5/ewma", "improved/5/moving"]),
            _doc(),  # a document without the field (an older service)
        ]
    )
    assert one == (
        "30 events stored, 30 processed; 1 chart can never alarm, the limit being above what "
        "the indicator reaches (improved/5/moving): a larger baseline or larger batches lower "
        "the limits"
    )
    assert "; 2 charts can never alarm" in two and "(improved/5/ewma, improved/5/moving)" in two
    assert older == "30 events stored, 30 processed"


def _latest(si: float, limit: float | None, *, indicator: str = "improved") -> dict[str, Any]:
    return {
        "batch_size": 20,
        "indicator": indicator,
        "chart": "moving",
        "sequence": 300,
        "si": si,
        "limit": limit,
        "location_m": 40.0,
    }


def test_the_banner_never_says_in_control_while_a_chart_is_above_its_limit() -> None:
    """An alarm resolved while its chart is still out of control leaves no open alarm: the
    banner says the chart is out of control, not "every chart is in control"."""
    est = {"baseline_state": "established", "last_error": None, "engine_config": {}}
    alarm = {"raised_at_sequence": 250, "nearest_pier_m": 40.0}
    cases = [
        {"doc": {**est, "latest": [_latest(12.0, 5.0)]}, "open": [], "piers": [20, 40]},
        {"doc": {**est, "latest": [_latest(3.0, 5.0)]}, "open": [], "piers": [20, 40]},
        # the paper indicator above its limit does not count when the improved one drives
        {
            "doc": {**est, "latest": [_latest(12.0, 5.0, indicator="paper")]},
            "open": [],
            "piers": [],
        },
        {"doc": {**est, "latest": [_latest(12.0, 5.0)]}, "open": [alarm], "piers": [20, 40]},
    ]
    out = _run_js([{"verdict_of": c} for c in cases])
    assert out[0] == {
        "className": "verdict alarm",
        "text": "No open alarm, but 1 chart is out of control now (batches of 20, moving "
        "chart): an alarm was resolved while its chart was still above the limit",
    }
    assert (
        out[1]
        == out[2]
        == {"className": "verdict", "text": "No open alarm: every chart is in control"}
    )
    assert out[3]["text"] == "Scour suspected near pier 2 (40 m) since event 250 (1 open alarm)"


def test_the_lost_count_is_the_status_count_not_the_listed_ones() -> None:
    """``lost_sequences`` lists at most the 100 highest; ``lost_count`` counts them all; the
    events processed are those taken in, not the sequences processed through."""
    listed = [{"sequence": s, "reason": "gap timeout"} for s in range(4931, 5031)]
    doc = _doc(
        lost_sequences=listed, lost_count=5000, processed_through_sequence=5030, events_processed=30
    )
    (text,) = bridge_state_texts([doc])
    assert text == "30 events stored, 30 processed; 5000 sequences lost"


def test_the_baseline_progress_counts_events_taken_in_not_sequences() -> None:
    """A bridge of baseline 80 that took in 2 events, sequences 1 and 10001 (the gap between
    declared lost): collecting, 2 of 80, not 80 of 80 (the bug hunt's case)."""
    doc = _doc(
        events_stored=2,
        processed_through_sequence=10001,
        events_processed=2,
        lost_count=9999,
        baseline_events=80,
        baseline_state="collecting",
    )
    (verdict,) = _run_js([{"verdict_of": {"doc": doc, "open": [], "piers": []}}])
    assert verdict["text"] == "Collecting the healthy baseline: 2 of 80 events"


def test_trains_left_out_and_the_speed_warning_are_stated() -> None:
    warning = "11 of the last 30 processed trains ran outside the baseline's speeds …"
    some, many = bridge_state_texts(
        [
            _doc(events_excluded=3, baseline_speed_range_m_s=[26.48, 32.78]),
            _doc(events_excluded=11, baseline_speed_range_m_s=None, speed_warning=warning),
        ]
    )
    assert some == (
        "30 events stored, 30 processed; 3 trains left out, their speed outside the "
        "baseline's (26.48–32.78 m/s)"
    )
    assert many.endswith("; 11 trains left out, their speed outside the baseline's; " + warning)
    doc = _doc(baseline_state="established", baseline_events=10, latest=[], speed_warning=warning)
    quiet = _doc(baseline_state="established", baseline_events=10, latest=[], events_excluded=3)
    warned, fine = _run_js(
        [{"verdict_of": {"doc": d, "open": [], "piers": []}} for d in (doc, quiet)]
    )
    assert warned == {
        "className": "verdict waiting",
        "text": "No open alarm, but the charts see too few trains: " + warning,
    }
    assert fine["text"] == "No open alarm: every chart is in control"
