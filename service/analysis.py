"""Offline analysis (the imperative shell of ``scourwatch analyze``): dataset -> Engine -> dict.

``analyze_dataset`` reads a ``scour-events/1`` directory, feeds every event through
:class:`service.detection.pipeline.Engine` in sequence order (exactly what the service does,
so the results are bit-identical to a replay), and collects the alarms and the S.I. series.
``plot_analysis`` draws the S.I. series, limits, alarm onsets and locations with matplotlib.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from service.dataset import DatasetError, iter_events, read_manifest
from service.detection.errors import DetectionInputError
from service.detection.pipeline import (
    AlarmChange,
    BridgeGeometry,
    Engine,
    EngineConfig,
    EventInput,
    EventResult,
    OpenAlarm,
)
from service.scoring import (
    AnswerError,
    check_answer_fits,
    check_answer_speed,
    coverage,
    score,
    validate_answer,
)


def geometry_from_manifest(manifest: dict[str, Any]) -> BridgeGeometry:
    """The manifest's bridge as a :class:`BridgeGeometry`.

    ``bridge.bridge_start_m`` (optional, [m] from the recording start) is a known bridge start;
    absent or null, the engine estimates the bridge ends from the baseline.
    """
    b = manifest["bridge"]
    start = b.get("bridge_start_m")
    return BridgeGeometry(
        spans_m=tuple(float(s) for s in b["spans_m"]),
        pier_positions_m=tuple(float(p) for p in b["pier_positions_m"]),
        length_m=float(b["length_m"]) if b.get("length_m") is not None else None,
        bridge_start_m=None if start is None else float(start),
    )


def event_input(event: dict[str, Any]) -> EventInput:
    """A wire event dict as an :class:`EventInput`, its samples at the precision the service
    stores them (float32, widened to float64), so that the offline result is the service's.

    A sample beyond the float32 range becomes infinite, which the engine refuses (the dataset
    reader refuses any beyond ``MAX_ABS_ACCEL_M_S2`` first, naming the sample); no overflow
    warning is raised here."""
    with np.errstate(over="ignore"):
        accel = np.asarray(event["accel_m_s2"], dtype=np.float32)
    return EventInput(
        sequence=int(event["sequence"]),
        sample_rate_hz=float(event["sample_rate_hz"]),
        speed_m_s=float(event["speed_m_s"]),
        accel_m_s2=accel.astype(np.float64),
    )


class ResultCollector:
    """Accumulates EventResults into the ``--json`` dict (alarm episodes and S.I. series)."""

    def __init__(self) -> None:
        self.events = 0
        self.baseline: Any = None
        self.series: dict[str, dict[str, Any]] = {}
        self.alarms: list[dict[str, Any]] = []
        self.excluded: list[dict[str, Any]] = []
        self._open: dict[tuple[int, str], dict[str, Any]] = {}

    def add(self, result: EventResult) -> None:
        self.events += 1
        if result.baseline is not None:
            self.baseline = result.baseline
        if result.excluded is not None:
            self.excluded.append({"sequence": result.sequence, "reason": result.excluded})
        for p in result.points:
            key = f"{p.indicator}/{p.chart}/{p.batch_size}"
            s = self.series.setdefault(
                key,
                {
                    "indicator": p.indicator,
                    "chart": p.chart,
                    "batch_size": p.batch_size,
                    "sequence": [],
                    "si": [],
                    "location_m": [],
                    "limit": None,
                },
            )
            s["sequence"].append(p.sequence)
            s["si"].append(p.si)
            s["location_m"].append(p.location_m)
            if p.limit is not None:
                s["limit"] = p.limit
        for c in result.alarm_changes:
            self._change(c)

    def _change(self, c: AlarmChange) -> None:
        key = (c.batch_size, c.chart)
        if c.kind == "raised":
            entry = {
                "batch_size": c.batch_size,
                "chart": c.chart,
                "indicator": c.indicator,
                "raised_at_sequence": c.raised_at_sequence,
                "cleared_at_sequence": None,
                "location_m": c.location_m,
                "nearest_pier_m": c.nearest_pier_m,
                "si": c.si,
                "limit": c.limit,
            }
            self.alarms.append(entry)
            self._open[key] = entry
        else:
            entry = self._open.pop(key)
            entry["cleared_at_sequence"] = c.sequence
            entry["location_m"] = c.location_m
            entry["nearest_pier_m"] = c.nearest_pier_m

    def finish(self, open_alarms: Iterable[OpenAlarm]) -> None:
        """Give still-open alarms the engine's robust location: the median over their
        out-of-control batches since the raise (what the live service stores, and what a
        clearing reports)."""
        for a in open_alarms:
            entry = self._open.get((a.batch_size, a.chart))
            if entry is not None and entry["raised_at_sequence"] == a.raised_at_sequence:
                entry["location_m"] = a.location_m
                entry["nearest_pier_m"] = a.nearest_pier_m


def analyze_events(
    events: Iterable[dict[str, Any]],
    *,
    geometry: BridgeGeometry,
    config: EngineConfig,
    progress: Callable[[int], None] | None = None,
) -> tuple[dict[str, Any], Engine]:
    """Run the engine over wire events; return the result dict (without score) and the engine."""
    engine = Engine(geometry, config)
    collector = ResultCollector()
    for ev in events:
        try:
            collector.add(engine.process(event_input(ev)))
        except DetectionInputError as exc:  # say which event (the same type and field)
            raise type(exc)(
                f"event sequence {ev.get('sequence')} ({ev.get('event_id')!r}): {exc}",
                field=exc.field,
            ) from exc
        if progress is not None:
            progress(1)

    collector.finish(engine.open_alarms())
    ends = engine.bridge_ends_m
    result: dict[str, Any] = {
        "bridge_start_m": ends[0] if ends else None,
        "bridge_end_m": ends[1] if ends else None,
        "bridge_ends_method": "given" if geometry.bridge_start_m is not None else "estimated",
        "bridge_start_interval_m": (
            (collector.baseline.provenance or {}).get("track_line_start_interval_m")
            if collector.baseline is not None
            else None
        ),
        "events": collector.events,
        "events_excluded": len(collector.excluded),
        "excluded": collector.excluded,
        "baseline_speed_range_m_s": (
            list(engine.speed_range_m_s) if engine.speed_range_m_s is not None else None
        ),
        "indicator": config.indicator,
        "alarms": collector.alarms,
        "limits": (
            [
                {"batch_size": b, "indicator": i, "chart": c, "limit": v}
                for (b, i, c), v in collector.baseline.limits.items()
            ]
            if collector.baseline is not None
            else []
        ),
        "series": collector.series,
        "provenance": collector.baseline.provenance if collector.baseline is not None else None,
    }
    return result, engine


def read_answer(
    answer_dir: str | Path, *, manifest: dict[str, Any] | None = None
) -> dict[str, Any]:
    """``answer.json`` of an answer directory (UTF-8, a byte-order mark allowed, as
    ``POST …/score`` allows it), checked against the ``manifest``'s bridge when given.

    Raises
    ------
    service.scoring.AnswerError
        Not readable, not JSON, not a valid answer key, or one for another bridge (the message
        names the file and the field).
    """
    path = Path(answer_dir) / "answer.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8-sig"))
    except OSError as exc:
        raise AnswerError(f"{path}: cannot read it ({exc.strerror or exc})", field="body") from None
    except ValueError as exc:  # also UnicodeDecodeError
        raise AnswerError(f"{path}: not valid JSON ({exc})", field="body") from None
    try:
        answer = validate_answer(data)
        if manifest is not None:
            geometry = geometry_from_manifest(manifest)
            check_answer_fits(
                answer,
                length_m=geometry.total_length_m,
                pier_positions_m=geometry.pier_positions_m,
                baseline_events=int(manifest["baseline_events"]),
            )
    except AnswerError as exc:
        raise AnswerError(f"{path}, {exc}", field=exc.field) from None
    return answer


def config_from_manifest(manifest: dict[str, Any], **overrides: Any) -> EngineConfig:
    """Engine defaults with the manifest's ``baseline_events``."""
    return EngineConfig(baseline_events=int(manifest["baseline_events"]), **overrides)


def analyze_dataset(
    dataset_dir: str | Path,
    *,
    answer_dir: str | Path | None = None,
    config: EngineConfig | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """The whole offline pipeline over a dataset directory (see ``scourwatch analyze``).

    Raises
    ------
    service.dataset.DatasetError
        A bad dataset (file, line, field named), or one with fewer events than its
        ``baseline_events`` (nothing monitored: field ``baseline_events``).
    service.detection.errors.DetectionInputError
        An event the engine cannot use.
    service.scoring.AnswerError
        An answer key that is not this dataset's (e.g. an event's ``speed_m_s`` differs).
    """
    manifest = read_manifest(dataset_dir)
    cfg = config or config_from_manifest(manifest)
    answer = None if answer_dir is None else read_answer(answer_dir, manifest=manifest)
    answer_path = None if answer_dir is None else Path(answer_dir) / "answer.json"
    events: Iterator[dict[str, Any]] = iter_events(dataset_dir)
    if answer is not None:
        events = _matching_answer(events, answer, answer_path=answer_path)
    result, _ = analyze_events(
        events, geometry=geometry_from_manifest(manifest), config=cfg, progress=progress
    )
    n_events = int(result["events"])
    if n_events < cfg.baseline_events:
        raise DatasetError(
            f"the baseline needs {cfg.baseline_events} events, but the dataset holds only "
            f"{n_events}: the baseline is incomplete, so nothing was monitored (no bridge ends "
            "estimated, no S.I., no alarm); add events to the dataset, or give a smaller "
            "baseline_events in the manifest",
            file=str(Path(dataset_dir) / "manifest.json"),
            field="baseline_events",
        )
    if answer is not None:
        try:
            covered = coverage(answer, events_analysed=n_events)
        except AnswerError as exc:
            raise AnswerError(f"{answer_path}, {exc}", field=exc.field) from None
        result["score"] = {
            **score(result["alarms"], answer, bridge_start_m_estimate=result["bridge_start_m"]),
            **covered,
        }
    return result


def _matching_answer(
    events: Iterable[dict[str, Any]], answer: dict[str, Any], *, answer_path: Path | None
) -> Iterator[dict[str, Any]]:
    """The events, each checked against the answer key's entry of its sequence
    (:func:`service.scoring.check_answer_speed`): another dataset's key of the same bridge and
    length is refused at the first event it does not describe."""
    for ev in events:
        try:
            check_answer_speed(
                answer, sequence=int(ev["sequence"]), speed_m_s=float(ev["speed_m_s"])
            )
        except AnswerError as exc:
            raise AnswerError(f"{answer_path}, {exc}", field=exc.field) from None
        yield ev


def _no_batch_text(result: dict[str, Any]) -> str:
    """What a figure without any S.I. point says: how far the analysis got."""
    provenance = result.get("provenance") or {}
    n = int(result["events"])
    lines = ["No moving batch is complete yet: no S.I. to plot.", f"Events analysed: {n}."]
    baseline = provenance.get("baseline_events")
    sizes = provenance.get("batch_sizes")
    if baseline is not None and sizes:
        b = min(int(x) for x in sizes)
        lines.append(
            f"Baseline: the first {baseline} events; the first S.I. point of batches of {b} "
            f"comes at event {max(int(baseline), b)} at the earliest on the moving chart and "
            f"{int(baseline) + b} on the EWMA chart (later if trains are left out)."
        )
    if result.get("bridge_start_m") is not None:
        lines.append(
            f"Bridge: {result['bridge_start_m']:.2f} m to {result['bridge_end_m']:.2f} m from the "
            f"recording start ({result.get('bridge_ends_method', 'estimated')})."
        )
    excluded = int(result.get("events_excluded") or 0)
    if excluded:
        lines.append(f"Trains left out of the batches (speed outside the baseline's): {excluded}.")
    return "\n".join(lines)


def plot_analysis(
    result: dict[str, Any], out_png: str | Path, *, onset_sequence: int | None = None
) -> None:
    """S.I. against event number for every batch size (Fig. 14) and locations (Fig. 15)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = result["series"]
    sizes = sorted({s["batch_size"] for s in series.values()}, reverse=True)
    if not sizes:  # e.g. fewer events than the baseline and the smallest batch: say so
        fig = plt.figure(figsize=(12, 2.6))
        fig.text(0.02, 0.92, _no_batch_text(result), va="top", ha="left", fontsize=10, wrap=True)
        fig.savefig(out_png, dpi=110)
        plt.close(fig)
        return
    fig, axes = plt.subplots(len(sizes), 3, figsize=(15, 2.6 * len(sizes)), squeeze=False)
    for row, b in enumerate(sizes):
        for col, ind in enumerate(("paper", "improved")):
            ax = axes[row][col]
            for chart, style in (("moving", "-"), ("ewma", "o-")):
                s = series.get(f"{ind}/{chart}/{b}")
                if not s:
                    continue
                ax.plot(s["sequence"], s["si"], style, ms=2, lw=0.8, label=f"{chart}")
                if s["limit"] is not None:
                    ax.axhline(
                        s["limit"], ls="--", lw=0.8, color="C3" if chart == "moving" else "C2"
                    )
            for a in result["alarms"]:
                if a["batch_size"] == b and a["indicator"] == ind:
                    ax.axvline(a["raised_at_sequence"], color="r", lw=0.6)
            if onset_sequence is not None:
                ax.axvline(onset_sequence, color="k", ls=":", lw=1)
            ax.set_title(f"{ind} S.I., batches of {b}", fontsize=9)
            ax.set_yscale("log")
            ax.legend(fontsize=7)
        ax = axes[row][2]
        for ind, color in (("paper", "C0"), ("improved", "C1")):
            s = series.get(f"{ind}/moving/{b}")
            if s:
                ax.plot(s["sequence"], s["location_m"], ".", ms=1.5, color=color, label=ind)
        if onset_sequence is not None:
            ax.axvline(onset_sequence, color="k", ls=":", lw=1)
        ax.set_title(f"location of max S (batches of {b}) [m]", fontsize=9)
        ax.legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("event number")
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
