"""A static report of one bridge with the dashboard's figures (matplotlib), for e-mailing.

The same four pictures as the dashboard, after the paper's figures:

* Fig. 13 — the baseline's mean CWT moduli against distance from the recording start, with
  the bridge ends (given in the geometry, or estimated from the baseline);
* Fig. 14 — the S.I. against event number for each batch size, with the control limit and the
  alarms;
* Fig. 15 — the location of the maximum against event number, with the piers;
* Fig. 9  — the current ``|ΔM|`` matrix over frequency and position on the bridge (and S).

The data come either from a running service (:func:`report_data_from_api`, httpx) or from an
offline analysis of a dataset directory (:func:`report_data_from_dataset`, through
:mod:`service.analysis`). :func:`render_pdf` and :func:`render_html` draw a
:class:`ReportData`; the output format follows the file's suffix (:func:`write_report`).
"""

from __future__ import annotations

import base64
import datetime as dt
import html
import io
import os
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from service.dashboard import figures

if TYPE_CHECKING:
    import httpx
    from matplotlib.figure import Figure


class ReportError(Exception):
    """The report cannot be made (bad source, unknown bridge, unreachable service...)."""


@dataclass
class Series:
    """The driving indicator's moving-batch S.I. of one batch size."""

    batch_size: int
    sequence: list[int]
    si: list[float]
    limit: list[float | None]
    location_m: list[float]
    #: the EWMA chart of the same batch size (one point every batch_size events)
    ewma_sequence: list[int] = field(default_factory=list)
    ewma_si: list[float] = field(default_factory=list)
    ewma_limit: list[float | None] = field(default_factory=list)


@dataclass
class ReportData:
    """Everything a report draws (plain lists; positions in metres, frequencies in hertz)."""

    bridge_id: str
    name: str
    length_m: float
    pier_positions_m: list[float]
    baseline_events: int
    indicator: str
    events_processed: int
    source: str
    series: dict[int, Series]
    alarms: list[dict[str, Any]]
    #: Fig. 13: positions_m (from the recording start), frequencies_hz, mean_moduli,
    #: bridge_start_m, bridge_end_m
    baseline: dict[str, Any] | None
    #: Fig. 9: batch_size, first_sequence, last_sequence, positions_m (from the bridge start),
    #: frequencies_hz, delta_moduli
    delta: dict[str, Any] | None
    #: processed events left out of the batches (their train outside the baseline's speeds)
    events_excluded: int = 0
    generated_at: str = field(
        default_factory=lambda: dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    )

    def first_alarm(self) -> dict[str, Any] | None:
        """The earliest-raised alarm that is not resolved, else ``None``."""
        open_ = [a for a in self.alarms if a.get("status", "firing") != "resolved"]
        return min(open_, key=lambda a: a["raised_at_sequence"]) if open_ else None

    def pier_label(self, position_m: float | None) -> str:
        """``pier 2 (40 m)`` for a pier position, else the position."""
        if position_m is None:
            return "–"
        for i, p in enumerate(self.pier_positions_m):
            if abs(p - position_m) < 1e-6:
                return f"pier {i + 1} ({p:g} m)"
        return f"{position_m:.1f} m"

    def charts_out_of_control(self) -> list[str]:
        """The charts whose newest S.I. is above its limit (``batches of 20, moving chart``)."""
        out: list[str] = []
        for b in sorted(self.series):
            s = self.series[b]
            for chart, si, limit in (("moving", s.si, s.limit), ("ewma", s.ewma_si, s.ewma_limit)):
                if si and limit and limit[-1] is not None and si[-1] > limit[-1]:
                    out.append(f"batches of {b}, {chart} chart")
        return out

    def verdict(self) -> str:
        """One sentence for the asset owner ("every chart in control" only when it is)."""
        a = self.first_alarm()
        if a is None:
            if self.baseline is None:
                return "The healthy baseline is not complete yet: no verdict."
            if not any(s.sequence or s.ewma_sequence for s in self.series.values()):
                return (
                    f"No batch is complete yet after {self.events_processed} events (the "
                    "baseline is): no chart has a point, so no verdict."
                )
            out = self.charts_out_of_control()
            if out:
                charts = "; ".join(out)
                return (
                    f"No open alarm after {self.events_processed} events, but "
                    f"{len(out)} chart{'s are' if len(out) > 1 else ' is'} out of control now "
                    f"({charts}): an alarm was resolved while its chart was still above the "
                    "limit."
                )
            return f"No open alarm after {self.events_processed} events: every chart in control."
        return (
            f"Scour suspected near {self.pier_label(a.get('nearest_pier_m'))} since event "
            f"{a['raised_at_sequence']} (batches of {a['batch_size']}, {a['chart']} chart)."
        )


# ---------------------------------------------------------------------- sources


def _get(client: httpx.Client, path: str, **params: Any) -> Any:
    import httpx

    try:
        r = client.get(path, params=params or None)
    except httpx.HTTPError as exc:
        raise ReportError(f"GET {path}: {type(exc).__name__}: {exc}") from exc
    if r.status_code == 409:
        return None
    if r.status_code >= 400:
        try:
            detail = r.json().get("detail", r.text)
        except ValueError:
            detail = r.text[:200]
        raise ReportError(f"GET {path}: HTTP {r.status_code}: {detail}")
    try:
        return r.json()
    except ValueError:
        kind = r.headers.get("content-type", "no Content-Type")
        raise ReportError(
            f"GET {path}: HTTP {r.status_code} answered with {kind}, not JSON (is --url the "
            "scourwatch service?)"
        ) from None


def report_data_from_api(
    url: str,
    bridge_id: str,
    *,
    token: str | None = None,
    client: httpx.Client | None = None,
) -> ReportData:
    """Read a bridge's figures from a running service.

    Parameters
    ----------
    url : str
        Base URL of the service, e.g. ``http://127.0.0.1:8000``.
    bridge_id : str
        The bridge.
    token : str, optional
        A ``read`` (or ``admin``) bearer token.
    client : httpx.Client, optional
        A client to use instead of a new one (its base URL and headers are used as they are).

    Raises
    ------
    ReportError
        Unreachable service, refused token, unknown bridge.
    """
    import httpx

    own = client is None
    if client is None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        client = httpx.Client(
            base_url=url.rstrip("/"), headers=headers, timeout=httpx.Timeout(300.0, connect=10.0)
        )
    try:
        bridge = _get(client, f"/v1/bridges/{bridge_id}")
        cfg = bridge.get("engine_config") or {}
        indicator = str(cfg.get("indicator", "improved"))
        sizes = sorted(cfg.get("batch_sizes", [20, 50, 100, 200]), reverse=True)
        series: dict[int, Series] = {}
        for b in sizes:
            s = Series(batch_size=b, sequence=[], si=[], limit=[], location_m=[])
            after = 0
            while True:
                doc = _get(
                    client,
                    f"/v1/bridges/{bridge_id}/indicator",
                    batch_size=b,
                    indicator=indicator,
                    chart="moving",
                    after_sequence=after,
                    limit=10_000,
                )
                for p in doc["points"]:
                    s.sequence.append(int(p["sequence"]))
                    s.si.append(float(p["si"]))
                    s.limit.append(p["limit"])
                    s.location_m.append(float(p["location_m"]))
                if len(doc["points"]) < 10_000:
                    break
                after = int(doc["next_after_sequence"])
            ewma = _get(
                client,
                f"/v1/bridges/{bridge_id}/indicator",
                batch_size=b,
                indicator=indicator,
                chart="ewma",
                limit=100_000,
            )
            for p in ewma["points"]:
                s.ewma_sequence.append(int(p["sequence"]))
                s.ewma_si.append(float(p["si"]))
                s.ewma_limit.append(p["limit"])
            if s.sequence or s.ewma_sequence:  # as from a dataset: no empty panel of a size
                series[b] = s
        alarm_doc = _get(client, "/v1/dashboard/alarms", bridge_id=bridge_id)
        alarms = [
            {
                "id": a["id"],
                "batch_size": int(a["labels"]["batch_size"]),
                "chart": a["labels"]["chart"],
                "indicator": a["labels"]["indicator"],
                "raised_at_sequence": a["raised_at_sequence"],
                "cleared_at_sequence": a["cleared_at_sequence"],
                "location_m": a["location_m"],
                "nearest_pier_m": a["nearest_pier_m"],
                "si": a["si"],
                "limit": a["limit"],
                "status": a["status"],
            }
            for a in alarm_doc["alarms"]
        ]
        baseline = _get(client, f"/v1/bridges/{bridge_id}/baseline/moduli")
        ends = bridge.get("bridge_ends") or {}
        if isinstance(baseline, dict) and ends.get("estimator") is not None:
            # which estimator found the ends, as a report from the dataset names it
            baseline.setdefault("bridge_ends_estimator", ends["estimator"])
        delta = _get(client, f"/v1/bridges/{bridge_id}/delta-moduli", batch_size=max(sizes))
    finally:
        if own:
            client.close()
    return ReportData(
        bridge_id=bridge_id,
        name=str(bridge["name"]),
        length_m=float(bridge["length_m"]),
        pier_positions_m=[float(p) for p in bridge["pier_positions_m"]],
        baseline_events=int(bridge["baseline_events"]),
        indicator=indicator,
        events_processed=int(bridge["events_processed"]),
        events_excluded=int(bridge.get("events_excluded", 0)),
        source=f"{url.rstrip('/')} (service)",
        series=series,
        alarms=alarms,
        baseline=baseline,
        delta=delta,
    )


def report_data_from_dataset(
    dataset_dir: str | Path,
    *,
    batch_sizes: tuple[int, ...] | None = None,
    progress: Callable[[int], None] | None = None,
) -> ReportData:
    """Run the offline analysis (:func:`service.analysis.analyze_events`) over a dataset.

    Parameters
    ----------
    dataset_dir : path
        A ``scour-events/1`` directory.
    batch_sizes : tuple of int, optional
        Moving-batch sizes; default the engine's.
    progress : callable, optional
        Called with 1 after each event.

    Raises
    ------
    service.dataset.DatasetError, service.detection.errors.DetectionInputError
    """
    from service.analysis import analyze_events, config_from_manifest, geometry_from_manifest
    from service.dataset import iter_events, read_manifest
    from service.detection.positioning import position_grid_m

    manifest = read_manifest(dataset_dir)
    overrides: dict[str, Any] = {}
    if batch_sizes is not None:
        overrides["batch_sizes"] = tuple(batch_sizes)
    config = config_from_manifest(manifest, **overrides)
    geometry = geometry_from_manifest(manifest)
    b_max = max(config.batch_sizes)
    first: list[figures.Record] = []
    # the newest batch is the newest b_max events taken in: excluded ones (out of the
    # baseline's speeds) are dropped after the analysis, so keep twice as many
    last: deque[tuple[int, figures.Record]] = deque(maxlen=2 * b_max)

    def tee() -> Iterator[dict[str, Any]]:
        for ev in iter_events(dataset_dir):
            rec = figures.Record(
                sample_rate_hz=float(ev["sample_rate_hz"]),
                speed_m_s=float(ev["speed_m_s"]),
                accel_m_s2=np.asarray(ev["accel_m_s2"], dtype=np.float64),
            )
            if len(first) < config.baseline_events:
                first.append(rec)
            last.append((int(ev["sequence"]), rec))
            yield ev

    result, engine = analyze_events(tee(), geometry=geometry, config=config, progress=progress)
    series: dict[int, Series] = {}
    for b in sorted(config.batch_sizes, reverse=True):
        s = result["series"].get(f"{config.indicator}/moving/{b}")
        if s is None:
            continue
        e = result["series"].get(f"{config.indicator}/ewma/{b}") or {"sequence": [], "si": []}
        series[b] = Series(
            batch_size=b,
            sequence=list(s["sequence"]),
            si=list(s["si"]),
            limit=[s["limit"]] * len(s["sequence"]),
            location_m=list(s["location_m"]),
            ewma_sequence=list(e["sequence"]),
            ewma_si=list(e["si"]),
            ewma_limit=[e.get("limit")] * len(e["sequence"]),
        )
    baseline: dict[str, Any] | None = None
    delta: dict[str, Any] | None = None
    ends = engine.bridge_ends_m
    record_mean = engine.baseline_record_mean
    if ends is not None and record_mean is not None and first:
        x, m = record_mean
        x, m = figures.downsample_columns(x, m, max_columns=600)
        bank = figures.filter_bank(config)
        baseline = {
            "positions_m": x,
            "frequencies_hz": bank.frequencies_hz,
            "mean_moduli": m,
            "bridge_start_m": ends[0],
            "bridge_end_m": ends[1],
            "bridge_ends_method": "given" if geometry.bridge_start_m is not None else "estimated",
            "bridge_ends_estimator": None
            if geometry.bridge_start_m is not None
            else "track-line"
            if engine.track_line is not None
            else "moduli-box",
        }
        positions = position_grid_m(
            start_m=0.0, length_m=geometry.total_length_m, step_m=config.position_step_m
        )
        ref = first[0].sample_rate_hz
        healthy = figures.bridge_mean_moduli(
            first, bank=bank, bridge_start_m=ends[0], positions_m=positions, ref_rate_hz=ref
        )
        left_out = {int(x["sequence"]) for x in result["excluded"]}
        taken = [(q, r) for q, r in last if q not in left_out][-b_max:]
        batch = [r for _, r in taken]
        current = figures.bridge_mean_moduli(
            batch, bank=bank, bridge_start_m=ends[0], positions_m=positions, ref_rate_hz=ref
        )
        delta = {
            "batch_size": b_max,
            "first_sequence": taken[0][0],
            "last_sequence": taken[-1][0],
            "positions_m": positions,
            "frequencies_hz": bank.frequencies_hz,
            "delta_moduli": figures.delta_moduli(healthy, current),
            "events_in_batch": len(taken),
        }
    bridge = manifest["bridge"]
    return ReportData(
        bridge_id=str(bridge["id"]),
        name=str(bridge.get("name", bridge["id"])),
        length_m=geometry.total_length_m,
        pier_positions_m=[float(p) for p in geometry.pier_positions_m],
        baseline_events=config.baseline_events,
        indicator=config.indicator,
        events_processed=int(result["events"]),
        events_excluded=int(result["events_excluded"]),
        source=f"{Path(dataset_dir).resolve()} (offline analysis)",
        series=series,
        alarms=[{**a, "status": "firing"} for a in result["alarms"]],
        baseline=baseline,
        delta=delta,
    )


# ---------------------------------------------------------------------- figures


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _alarms_of(data: ReportData, b: int) -> list[dict[str, Any]]:
    return [a for a in data.alarms if a["batch_size"] == b and a["indicator"] == data.indicator]


def _no_batch_figure(title: str, data: ReportData) -> Figure | None:
    """A figure that says why there is nothing to draw yet, or None when some batch exists."""
    if any(len(s.sequence) for s in data.series.values()):
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 2.4))
    if data.events_processed < data.baseline_events:
        why = (
            f"No batch yet: the healthy baseline holds {data.events_processed} of its "
            f"{data.baseline_events} events."
        )
    else:
        why = f"No batch yet after {data.events_processed} events."
    ax.text(0.5, 0.5, why, ha="center", va="center", fontsize=11, transform=ax.transAxes)
    ax.set_axis_off()
    fig.suptitle(title, fontsize=12)
    fig.tight_layout()
    return fig


def figure_si(data: ReportData) -> Figure:
    """Fig. 14: S.I. against event number per batch size, limit dashed, alarms as triangles."""
    empty = _no_batch_figure("Scour indicator against event number (cf. Fig. 14)", data)
    if empty is not None:
        return empty
    plt = _pyplot()
    sizes = list(data.series)
    fig, axes = plt.subplots(len(sizes) or 1, 1, figsize=(10, 2.4 * max(1, len(sizes))))
    axes = np.atleast_1d(axes)
    for ax, b in zip(axes, sizes, strict=False):
        s = data.series[b]
        si = np.asarray(s.si, dtype=np.float64)
        # log axis: a numerically zero S.I. (the batch that is the baseline) is not drawn
        si = np.where(si > (si.max() if si.size else 0.0) * 1e-9, si, np.nan)
        # a single batch (the baseline just complete) is a point, which a line without a
        # marker does not draw
        dot = {"marker": "o", "ms": 4} if len(s.sequence) == 1 else {}
        ax.plot(s.sequence, si, color="#1d2330", lw=0.9, label="S.I.", **dot)
        lim = [np.nan if v is None else v for v in s.limit]
        ax.plot(s.sequence, lim, color="#c62828", ls="--", lw=1.3, label="control limit", **dot)
        if s.ewma_sequence:
            ax.plot(s.ewma_sequence, s.ewma_si, ".-", color="#ef6c00", lw=1, ms=3, label="EWMA")
            elim = [np.nan if v is None else v for v in s.ewma_limit]
            # one EWMA batch is a point, which a dotted line without a marker does not draw
            edot = {"marker": "_", "ms": 10} if len(s.ewma_sequence) == 1 else {}
            ax.plot(s.ewma_sequence, elim, ":", color="#ef6c00", lw=1.2, label="EWMA limit", **edot)
        si_at = dict(zip(s.sequence, s.si, strict=True))
        ewma_at = dict(zip(s.ewma_sequence, s.ewma_si, strict=True))
        raised = [a["raised_at_sequence"] for a in _alarms_of(data, b)]
        if raised and s.sequence:
            ax.axvspan(min(raised), max(s.sequence), color="#c62828", alpha=0.07, lw=0)
        for a in _alarms_of(data, b):
            q = a["raised_at_sequence"]
            ax.axvline(q, color="#c62828", ls=":", lw=1.2)
            at = ewma_at if a["chart"] == "ewma" and q in ewma_at else si_at
            if q in at:
                ax.plot([q], [at[q]], "^", color="#c62828", ms=9)
        ax.set_yscale("log")
        ax.set_ylabel("S.I.")
        ax.set_title(f"Batches of {b} events ({data.indicator} S.I.)", fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper left", fontsize=8)
    axes[-1].set_xlabel("event number")
    fig.suptitle("Scour indicator against event number (cf. Fig. 14)", fontsize=12)
    fig.tight_layout()
    return fig


def _location_title(data: ReportData) -> str:
    """Fig. 15's title: what the plotted location is for the report's indicator (the paper's:
    the maximum of S; the improved one's: the median of the short rows' peaks, §6)."""
    if data.indicator == "paper":
        return "Location of the maximum of S on the bridge (cf. Fig. 15)"
    return "Location of the change on the bridge: median of the short rows' z² peaks (cf. Fig. 15)"


def figure_location(data: ReportData) -> Figure:
    """Fig. 15: location of the maximum against event number, piers drawn, red after alarms."""
    title = _location_title(data)
    empty = _no_batch_figure(title, data)
    if empty is not None:
        return empty
    plt = _pyplot()
    sizes = list(data.series)
    fig, axes = plt.subplots(len(sizes) or 1, 1, figsize=(10, 2.4 * max(1, len(sizes))))
    axes = np.atleast_1d(axes)
    for ax, b in zip(axes, sizes, strict=False):
        s = data.series[b]
        raised = [a["raised_at_sequence"] for a in _alarms_of(data, b)]
        onset = min(raised) if raised else None
        q = np.asarray(s.sequence)
        x = np.asarray(s.location_m)
        before = q < onset if onset is not None else np.ones(q.size, bool)
        ax.plot(q[before], x[before], ".", color="#6b7385", ms=3, label="location")
        ax.plot(q[~before], x[~before], ".", color="#c62828", ms=4, label="since an alarm")
        for i, p in enumerate(data.pier_positions_m):
            ax.axhline(p, color="#3f6fd8", ls="--", lw=0.9)
            ax.text(
                q.max() if q.size else 0,
                p,
                f" pier {i + 1} ({p:g} m)",
                va="bottom",
                ha="right",
                fontsize=7,
                color="#3f6fd8",
            )
        for edge in (0.0, data.length_m):
            ax.axhline(edge, color="#5b6475", lw=0.9)
        for r in raised:
            ax.axvline(r, color="#c62828", ls=":", lw=1.2)
        if onset is not None and q.size:
            ax.axvspan(onset, q.max(), color="#c62828", alpha=0.07, lw=0)
        ax.set_ylim(-5, data.length_m + 5)
        ax.set_ylabel("location [m]")
        ax.set_title(f"Batches of {b} events", fontsize=10)
    axes[0].legend(loc="upper left", fontsize=8)
    axes[-1].set_xlabel("event number")
    fig.suptitle(title, fontsize=12)
    fig.tight_layout()
    return fig


def _heat(ax: Any, x: Any, f: Any, z: Any, label: str, *, cax: Any = None) -> Any:
    z = np.asarray(z, dtype=np.float64)
    vmax = float(np.quantile(z, 0.995)) if z.size else 1.0
    mesh = ax.pcolormesh(
        np.asarray(x),
        np.asarray(f),
        z,
        shading="nearest",
        cmap="viridis",
        vmin=0,
        vmax=vmax,
        rasterized=True,
    )
    cb = ax.figure.colorbar(mesh, ax=None if cax is not None else ax, cax=cax)
    cb.set_label(label)
    ax.set_ylabel("frequency [Hz]")
    return mesh


def figure_baseline(data: ReportData) -> Figure | None:
    """Fig. 13: baseline mean moduli over distance, the bridge ends as white lines."""
    if data.baseline is None:
        return None
    plt = _pyplot()
    d = data.baseline
    fig, ax = plt.subplots(figsize=(10, 4.2))
    _heat(ax, d["positions_m"], d["frequencies_hz"], d["mean_moduli"], "mean |W|")
    start, end = float(d["bridge_start_m"]), float(d["bridge_end_m"])
    for v, name in ((start, "bridge start"), (end, "bridge end")):
        ax.axvline(v, color="white", lw=2.2)
        ax.text(
            v,
            float(np.max(d["frequencies_hz"])),
            f" {name} {v:.1f} m",
            color="white",
            va="top",
            ha="left",
            fontsize=9,
            fontweight="bold",
        )
    for p in data.pier_positions_m:
        ax.axvline(start + p, color="white", lw=0.8, ls="--", alpha=0.6)
    ax.set_xlabel("distance from the recording start [m]")
    method = d.get("bridge_ends_method", "estimated")
    if d.get("bridge_ends_estimator") == "track-line":
        method = "estimated (sleeper-passing line)"
    elif d.get("bridge_ends_estimator") == "moduli-box":
        method = "estimated (box fit to these moduli)"
    ax.set_title(
        f"Baseline mean CWT moduli of {data.baseline_events} events and the {method} bridge "
        "ends (cf. Fig. 13)",
        fontsize=11,
    )
    fig.tight_layout()
    return fig


def figure_delta(data: ReportData) -> Figure | None:
    """Fig. 9: the current |ΔM| over frequency and position, S above, piers dashed."""
    if data.delta is None:
        return None
    plt = _pyplot()
    d = data.delta
    z = np.asarray(d["delta_moduli"], dtype=np.float64)
    x = np.asarray(d["positions_m"], dtype=np.float64)
    fig = plt.figure(figsize=(10, 5.4))
    grid = fig.add_gridspec(2, 2, height_ratios=[1, 3], width_ratios=[40, 1], hspace=0.08)
    ax = fig.add_subplot(grid[1, 0])
    ax_s = fig.add_subplot(grid[0, 0], sharex=ax)
    cax = fig.add_subplot(grid[1, 1])
    ax_s.tick_params(labelbottom=False)
    s = z.sum(axis=0)
    ax_s.plot(x, s, color="#c62828")
    k = int(np.argmax(s))
    ax_s.plot([x[k]], [s[k]], "o", color="#c62828")
    ax_s.annotate(
        f"max at {x[k]:.0f} m",
        (x[k], s[k]),
        textcoords="offset points",
        xytext=(6, -12),
        fontsize=8,
    )
    ax_s.set_ylabel("S (Eq. 11)")
    _heat(ax, x, d["frequencies_hz"], z, "|ΔM|", cax=cax)
    for i, p in enumerate(data.pier_positions_m):
        for a in (ax, ax_s):
            a.axvline(p, color="white" if a is ax else "#3f6fd8", ls="--", lw=1)
        ax.text(
            p,
            float(np.max(d["frequencies_hz"])),
            f" P{i + 1}",
            color="white",
            va="top",
            fontsize=8,
            fontweight="bold",
        )
    ax.set_xlabel("position on the bridge [m]")
    held = d.get("events_in_batch", d["batch_size"])
    batch = (
        f"batch of {d['batch_size']}"
        if held >= d["batch_size"]
        else f"{held} events: the batch of {d['batch_size']} is not full yet"
    )
    ax_s.set_title(
        f"|M_healthy − M_batch| of events {d['first_sequence']}–{d['last_sequence']} "
        f"({batch}, cf. Fig. 9)",
        fontsize=11,
    )
    fig.subplots_adjust(left=0.08, right=0.92, top=0.93, bottom=0.1)
    return fig


def figures_of(data: ReportData) -> list[tuple[str, Figure]]:
    """The report's figures in order, with captions (missing ones are left out)."""
    out: list[tuple[str, Figure]] = [
        ("Scour indicator against event number (Fig. 14)", figure_si(data)),
        ("Location of the maximum against event number (Fig. 15)", figure_location(data)),
    ]
    b = figure_baseline(data)
    if b is not None:
        out.append(("Baseline mean moduli and bridge ends (Fig. 13)", b))
    d = figure_delta(data)
    if d is not None:
        out.append(("Current |ΔM| over frequency and position (Fig. 9)", d))
    return out


# ---------------------------------------------------------------------- output


def _alarm_rows(data: ReportData) -> list[list[str]]:
    return [
        [
            str(a["raised_at_sequence"]),
            f"{a['indicator']} {a['chart']}, batches of {a['batch_size']}",
            data.pier_label(a.get("nearest_pier_m")),
            f"{a['location_m']:.1f} m",
            f"{a['si']:.3g} / {a['limit']:.3g}",
            str(a.get("status", "")),
        ]
        for a in sorted(data.alarms, key=lambda a: a["raised_at_sequence"])
    ]


_ALARM_HEAD = ["raised at event", "chart", "nearest pier", "location", "S.I. / limit", "status"]


def _summary_lines(data: ReportData) -> list[str]:
    return [
        f"Bridge: {data.name} ({data.bridge_id}), {data.length_m:g} m, piers at "
        + ", ".join(f"{p:g}" for p in data.pier_positions_m)
        + " m",
        f"Source: {data.source}; {data.events_processed} events processed"
        + (
            f" ({data.events_excluded} left out of the batches, their train outside the "
            "baseline's speeds)"
            if data.events_excluded
            else ""
        )
        + f"; baseline "
        f"{data.baseline_events} events; alarms driven by the {data.indicator} indicator",
        f"Generated {data.generated_at} by scourwatch",
    ]


def render_pdf(data: ReportData, out: str | Path) -> None:
    """A PDF: a summary page, then one page per figure."""
    plt = _pyplot()
    from matplotlib.backends.backend_pdf import PdfPages

    with PdfPages(str(out)) as pdf:
        fig = plt.figure(figsize=(10, 7.5))
        fig.text(0.06, 0.92, f"Scour monitoring report: {data.name}", fontsize=18, weight="bold")
        alarm = data.first_alarm() is not None
        fig.text(
            0.06,
            0.85,
            data.verdict(),
            fontsize=13,
            weight="bold",
            color="#c62828" if alarm else "#2e7d32",
        )
        for i, line in enumerate(_summary_lines(data)):
            fig.text(0.06, 0.79 - 0.035 * i, line, fontsize=9)
        rows = _alarm_rows(data)
        if rows:
            ax = fig.add_axes((0.06, 0.08, 0.88, 0.55))
            ax.axis("off")
            table = ax.table(cellText=rows[:25], colLabels=_ALARM_HEAD, loc="upper left")
            table.auto_set_font_size(False)
            table.set_fontsize(8)
        else:
            fig.text(0.06, 0.6, "No alarm.", fontsize=11)
        pdf.savefig(fig)
        plt.close(fig)
        for _, f in figures_of(data):
            pdf.savefig(f)
            plt.close(f)
        info = pdf.infodict()
        info["Title"] = f"scourwatch report {data.bridge_id}"
        info["Creator"] = "scourwatch"


def _png(fig: Figure) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    _pyplot().close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def render_html(data: ReportData, out: str | Path) -> None:
    """One self-contained HTML file (figures as embedded PNG), safe to e-mail."""
    e = html.escape
    alarm = data.first_alarm() is not None
    rows = "".join(
        "<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in _alarm_rows(data)
    )
    table = (
        "<table><thead><tr>"
        + "".join(f"<th>{e(h)}</th>" for h in _ALARM_HEAD)
        + f"</tr></thead><tbody>{rows}</tbody></table>"
        if rows
        else "<p>No alarm.</p>"
    )
    figs = "".join(
        f'<figure><img alt="{e(cap)}" src="data:image/png;base64,{_png(f)}">'
        f"<figcaption>{e(cap)}</figcaption></figure>"
        for cap, f in figures_of(data)
    )
    doc = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>scourwatch report {e(data.bridge_id)}</title>
<style>
body {{ font: 14px/1.45 system-ui, sans-serif; color: #1d2330; max-width: 1100px;
       margin: 2em auto; padding: 0 1em; }}
.verdict {{ font-size: 1.25em; font-weight: 700; padding: .5em .8em; border-radius: 6px;
           background: {"#ffebee" if alarm else "#e8f5e9"};
           color: {"#c62828" if alarm else "#2e7d32"}; }}
table {{ border-collapse: collapse; }} td, th {{ padding: .3em .7em;
  border-bottom: 1px solid #d9dde5; text-align: left; }}
figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; }}
figcaption {{ color: #5b6475; }}
</style></head><body>
<h1>Scour monitoring report: {e(data.name)}</h1>
<p class="verdict">{e(data.verdict())}</p>
{"".join(f"<p>{e(line)}</p>" for line in _summary_lines(data))}
<h2>Alarms</h2>
{table}
<h2>Figures</h2>
{figs}
</body></html>
"""
    Path(out).write_text(doc, encoding="utf-8")


def write_report(data: ReportData, out: str | Path) -> str:
    """Render to ``out`` by its suffix (``.pdf`` or ``.html``/``.htm``); returns the format.

    Raises
    ------
    ReportError
        Another suffix.
    """
    target = Path(out)
    suffix = target.suffix.lower()
    if suffix == ".pdf":
        render, kind = render_pdf, "pdf"
    elif suffix in (".html", ".htm"):
        render, kind = render_html, "html"
    else:
        raise ReportError(f"OUT must end in .pdf or .html, not {suffix or 'nothing'!r}")
    # rendered next to it, then moved in place: a failure while drawing leaves no half-written
    # report (the PDF's summary page is saved before the figures are drawn), and an earlier
    # report of that name stays whole
    partial = target.with_name(f".{target.name}.{os.getpid()}.partial{target.suffix}")
    try:
        render(data, partial)
        os.replace(partial, target)
    finally:
        partial.unlink(missing_ok=True)
    return kind
