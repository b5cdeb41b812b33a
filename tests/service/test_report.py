"""The static report and the figure recomputations behind it and the dashboard.

Known answers: the recomputed Fig. 13 and baseline matrices equal what the engine itself holds
for the same records; ``|ΔM|`` of a batch against itself is zero. Then the report renders a
small synthetic dataset to PDF and HTML, through the function and through ``scourwatch``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose
from typer.testing import CliRunner

from service.dashboard import figures
from service.detection.pipeline import BridgeGeometry, Engine, EngineConfig, EventInput
from service.detection.positioning import position_grid_m
from service.report import ReportData, report_data_from_dataset, write_report

GEOMETRY = BridgeGeometry(spans_m=(20.0,) * 6, pier_positions_m=(20.0, 40.0, 60.0, 80.0, 100.0))
N_BASELINE = 12
N_EVENTS = 40
ONSET = 24


def synthetic_event(sequence: int, *, scoured: bool) -> dict[str, Any]:
    """Noise plus a 3.7 Hz response over the bridge (60–180 m from the recording start) and,
    when scoured, a 6.5 Hz component over 130–150 m (the 80 m pier). [m/s²]"""
    rng = np.random.default_rng([7, sequence])
    speed_m_s = 28.0 + 4.0 * rng.random()
    fs = 400.0
    n = int(250.0 / speed_m_s * fs)
    t = np.arange(n) / fs
    x_m = speed_m_s * t
    accel = 0.05 * rng.standard_normal(n) + 0.2 * np.sin(2 * np.pi * 3.7 * t) * (
        (x_m > 60.0) & (x_m < 180.0)
    )
    if scoured:
        accel += 0.3 * np.sin(2 * np.pi * 6.5 * t) * ((x_m > 130.0) & (x_m < 150.0))
    return {
        "event_id": f"syn-{sequence:05d}",
        "sequence": sequence,
        "recorded_at": f"2026-01-01T{sequence // 3600:02d}:{sequence // 60 % 60:02d}:"
        f"{sequence % 60:02d}Z",
        "sample_rate_hz": fs,
        "speed_m_s": speed_m_s,
        "accel_m_s2": [float(a) for a in accel],
    }


def _record(ev: dict[str, Any]) -> figures.Record:
    return figures.Record(
        sample_rate_hz=ev["sample_rate_hz"],
        speed_m_s=ev["speed_m_s"],
        accel_m_s2=np.asarray(ev["accel_m_s2"], dtype=np.float64),
    )


@pytest.fixture(scope="module")
def events() -> list[dict[str, Any]]:
    return [synthetic_event(i, scoured=i >= ONSET) for i in range(1, N_EVENTS + 1)]


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory: pytest.TempPathFactory, events: list[dict[str, Any]]) -> Path:
    d = tmp_path_factory.mktemp("report-dataset")
    manifest = {
        "format": "scour-events/1",
        "bridge": {
            "id": "syn-bridge",
            "name": "Synthetic six-span bridge",
            "length_m": 120.0,
            "spans_m": list(GEOMETRY.spans_m),
            "pier_positions_m": list(GEOMETRY.pier_positions_m),
        },
        "baseline_events": N_BASELINE,
        "description": f"{N_EVENTS} synthetic crossings",
    }
    (d / "manifest.json").write_text(json.dumps(manifest))
    with open(d / "events.jsonl", "w", encoding="utf-8") as f:
        for ev in events:
            f.write(json.dumps(ev) + "\n")
    return d


def test_recomputed_baseline_matrices_equal_the_engines(events: list[dict[str, Any]]) -> None:
    config = EngineConfig(baseline_events=N_BASELINE, batch_sizes=(4,))
    engine = Engine(GEOMETRY, config)
    baseline = None
    for ev in events[:N_BASELINE]:
        result = engine.process(
            EventInput(
                sequence=ev["sequence"],
                sample_rate_hz=ev["sample_rate_hz"],
                speed_m_s=ev["speed_m_s"],
                accel_m_s2=np.asarray(ev["accel_m_s2"]),
            )
        )
        baseline = result.baseline or baseline
    assert baseline is not None and engine.baseline_record_mean is not None
    records = [_record(ev) for ev in events[:N_BASELINE]]
    bank = figures.filter_bank(config)
    # Fig. 13: the engine's own accumulation over distance from the recording start
    x_ref, m_ref = engine.baseline_record_mean
    x, m = figures.record_mean_moduli(records, bank=bank, step_m=config.record_step_m)
    assert_allclose(x, x_ref)
    assert_allclose(m, m_ref, rtol=1e-10, atol=1e-12)
    # Eq. 9 on the bridge grid: the engine keeps float32 matrices, hence the tolerance
    positions = position_grid_m(
        start_m=0.0, length_m=GEOMETRY.total_length_m, step_m=config.position_step_m
    )
    assert_allclose(positions, baseline.positions_m)
    healthy = figures.bridge_mean_moduli(
        records,
        bank=bank,
        bridge_start_m=baseline.bridge_start_m,
        positions_m=positions,
        ref_rate_hz=records[0].sample_rate_hz,
    )
    assert_allclose(healthy, baseline.mean_moduli, rtol=2e-6, atol=1e-6 * healthy.max())
    # |ΔM| of the baseline against itself vanishes; against a scaled copy it is known
    assert np.abs(figures.delta_moduli(healthy, baseline.mean_moduli)).max() < 1e-5 * m.max()
    assert_allclose(figures.delta_moduli(healthy, 1.5 * healthy), 0.5 * healthy)


def test_delta_and_downsampling_checks() -> None:
    with pytest.raises(ValueError, match="shapes differ"):
        figures.delta_moduli(np.zeros((2, 3)), np.zeros((3, 2)))
    x = np.arange(10.0)
    z = np.vstack([x, 2 * x])
    xs, zs = figures.downsample_columns(x, z, max_columns=5)
    assert_allclose(xs, [0.5, 2.5, 4.5, 6.5, 8.5])
    assert_allclose(zs, np.array([[0.5, 2.5, 4.5, 6.5, 8.5], [1.0, 5.0, 9.0, 13.0, 17.0]]))
    with pytest.raises(ValueError, match="records"):
        figures.record_mean_moduli([], bank=figures.filter_bank(EngineConfig()), step_m=1.0)


@pytest.fixture(scope="module")
def report_data(dataset_dir: Path) -> ReportData:
    return report_data_from_dataset(dataset_dir, batch_sizes=(8, 4))


def test_report_data_from_a_dataset(report_data: ReportData, dataset_dir: Path) -> None:
    d = report_data
    assert d.bridge_id == "syn-bridge" and d.events_processed == N_EVENTS
    assert sorted(d.series) == [4, 8]
    for b, s in d.series.items():
        # one moving-batch point per event from the baseline's last event on
        assert s.sequence == list(range(N_BASELINE, N_EVENTS + 1)), b
        assert len(s.si) == len(s.location_m) == len(s.limit)
    assert d.baseline is not None and d.delta is not None
    bl = d.baseline
    assert np.asarray(bl["mean_moduli"]).shape == (
        len(bl["frequencies_hz"]),
        len(bl["positions_m"]),
    )
    # the synthetic bridge response spans 60–180 m from the recording start
    assert 45.0 < bl["bridge_start_m"] < 75.0 and 165.0 < bl["bridge_end_m"] < 195.0
    dm = np.asarray(d.delta["delta_moduli"])
    assert dm.shape == (len(d.delta["frequencies_hz"]), len(d.delta["positions_m"]))
    assert (d.delta["first_sequence"], d.delta["last_sequence"]) == (N_EVENTS - 7, N_EVENTS)
    # the scour signal lies over 70–90 m of the bridge: |ΔM| peaks there (±15 m)
    profile = dm.sum(axis=0)
    peak_m = float(np.asarray(d.delta["positions_m"])[int(np.argmax(profile))])
    assert abs(peak_m - (80.0 + 60.0 - bl["bridge_start_m"])) < 15.0, peak_m


def test_report_renders_pdf_and_html(report_data: ReportData, tmp_path: Path) -> None:
    pdf, page = tmp_path / "r.pdf", tmp_path / "r.html"
    assert write_report(report_data, pdf) == "pdf"
    assert write_report(report_data, page) == "html"
    data = pdf.read_bytes()
    assert data.startswith(b"%PDF")
    assert data.count(b"/Type /Page\n") + data.count(b"/Type /Page ") >= 5  # summary + 4 figures
    text = page.read_text()
    assert text.count('src="data:image/png;base64,') == 4
    for caption in ("Fig. 14", "Fig. 15", "Fig. 13", "Fig. 9"):
        assert caption in text
    assert report_data.verdict() in text


@pytest.mark.parametrize(
    ("sizes", "message"),
    [
        ("5,5", "--batch-sizes must be distinct, not '5,5' (5 repeated)"),
        ("8,4,8,4", "--batch-sizes must be distinct, not '8,4,8,4' (4, 8 repeated)"),
        ("0,5", "--batch-sizes needs at least one size >= 1"),
    ],
)
def test_report_names_unusable_batch_sizes(
    dataset_dir: Path, tmp_path: Path, sizes: str, message: str
) -> None:
    """Repeated sizes used to be reported as "unusable event (field 'batch_sizes')", after
    reading the dataset: a setting is named as the option, before any work."""
    from service.cli import app

    out = tmp_path / "r.html"
    r = CliRunner().invoke(app, ["report", str(dataset_dir), str(out), "--batch-sizes", sizes])
    assert r.exit_code == 2
    assert r.stderr.strip().splitlines() == [f"error: {message}"]
    assert not out.exists()


def test_report_command(dataset_dir: Path, tmp_path: Path) -> None:
    from service.cli import app

    runner = CliRunner()
    out = tmp_path / "cli.html"
    r = runner.invoke(app, ["report", str(dataset_dir), str(out), "--batch-sizes", "8,4", "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout.strip().splitlines()[-1])
    assert doc["format"] == "html" and doc["events_processed"] == N_EVENTS
    assert all(doc["figures"].values())
    assert out.read_text().count("data:image/png") == 4
    bad = runner.invoke(app, ["report", str(dataset_dir), str(tmp_path / "x.docx")])
    assert bad.exit_code == 2 and "must end in .pdf or .html" in bad.output
    bad = runner.invoke(app, ["report", str(tmp_path), str(out)])
    assert bad.exit_code == 2 and "not a dataset directory" in bad.output
    bad = runner.invoke(app, ["report", "--url", "http://127.0.0.1:9", str(out)])
    assert bad.exit_code == 2 and "--bridge is required" in bad.output
    bad = runner.invoke(app, ["report", "--url", "http://127.0.0.1:9", "--bridge", "b", str(out)])
    assert bad.exit_code == 2 and "GET /v1/bridges/b" in bad.output
    bad = runner.invoke(app, ["report", str(dataset_dir), str(out), "--batch-sizes", "a,b"])
    assert bad.exit_code == 2 and "--batch-sizes" in bad.output
    # an OUT that cannot be written: a message before the work, not a traceback after it
    for where, why in (
        ("/nonexistent/d/r.html", "the directory /nonexistent/d does not exist"),
        (str(tmp_path / "dir.html"), "is a directory"),
    ):
        (tmp_path / "dir.html").mkdir(exist_ok=True)
        for args in (
            [str(dataset_dir), where],
            ["--url", "http://127.0.0.1:9", "--bridge", "b", where],
        ):
            bad = runner.invoke(app, ["report", *args])
            assert bad.exit_code == 2 and isinstance(bad.exception, SystemExit), bad.output
            assert f"cannot write {where}" in bad.output and why in bad.output


def _verdict_data(si: list[float], limit: list[float | None], alarms: list[dict[str, Any]]) -> Any:
    from service.report import ReportData, Series

    s = Series(
        batch_size=5,
        sequence=list(range(10, 10 + len(si))),
        si=si,
        limit=limit,
        location_m=[40.0] * len(si),
    )
    return ReportData(
        bridge_id="b",
        name="b",
        length_m=120.0,
        pier_positions_m=[20.0, 40.0],
        baseline_events=9,
        indicator="paper",
        events_processed=9 + len(si),
        source="test",
        series={5: s},
        alarms=alarms,
        baseline={"bridge_start_m": 0.0},
        delta=None,
    )


def test_the_verdict_never_says_in_control_while_a_chart_is_above_its_limit() -> None:
    """An alarm resolved while its chart is still out of control leaves no open alarm; the
    verdict says the chart is out of control instead of "every chart in control"."""
    resolved = [
        {
            "raised_at_sequence": 11,
            "status": "resolved",
            "batch_size": 5,
            "chart": "moving",
            "nearest_pier_m": 40.0,
        }
    ]
    above = _verdict_data([1.0, 4000.0, 4200.0], [360.0] * 3, resolved)
    assert above.verdict() == (
        "No open alarm after 12 events, but 1 chart is out of control now (batches of 5, "
        "moving chart): an alarm was resolved while its chart was still above the limit."
    )
    back = _verdict_data([1.0, 4000.0, 100.0], [360.0] * 3, resolved)
    assert back.verdict() == "No open alarm after 12 events: every chart in control."
    firing = [{**resolved[0], "status": "firing"}]
    assert (
        _verdict_data([1.0, 4000.0], [360.0] * 2, firing)
        .verdict()
        .startswith("Scour suspected near pier 2 (40 m) since event 11")
    )


def test_a_report_before_the_baseline_is_complete_says_so(
    dataset_dir: Path, tmp_path: Path
) -> None:
    """A dataset that holds fewer events than its baseline: the report is written (as the
    service's report of a new bridge is), its verdict gives none, and the S.I. and location
    figures say how far the baseline is instead of drawing empty axes (matplotlib had warned
    "No artists with labels found to put in legend")."""
    import warnings

    from service.report import figure_location, figure_si

    short = tmp_path / "short"
    short.mkdir()
    manifest = json.loads((dataset_dir / "manifest.json").read_text())
    manifest["baseline_events"] = N_EVENTS + 10
    (short / "manifest.json").write_text(json.dumps(manifest))
    (short / "events.jsonl").write_text((dataset_dir / "events.jsonl").read_text())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        data = report_data_from_dataset(short)
        assert data.verdict() == "The healthy baseline is not complete yet: no verdict."
        for fig in (figure_si(data), figure_location(data)):
            texts = [t.get_text() for ax in fig.axes for t in ax.texts]
            assert texts == [
                f"No batch yet: the healthy baseline holds {N_EVENTS} of its "
                f"{N_EVENTS + 10} events."
            ]
        out = tmp_path / "short.html"
        assert write_report(data, out) == "html"
    assert "not complete yet" in out.read_text()


def test_a_single_batch_is_drawn_as_a_point_within_the_axis() -> None:
    """The baseline just complete gives one batch per size: its S.I. and limit were lines of
    one point, invisible, on a log axis of 1-10 that left out an S.I. of 0.83."""
    from service.report import figure_si

    data = _verdict_data([0.83], [10.8], [])
    fig = figure_si(data)
    [ax] = fig.axes
    si_line, limit_line = ax.get_lines()[:2]
    assert si_line.get_marker() == "o" and limit_line.get_marker() == "o"
    low, high = ax.get_ylim()
    assert low < 0.83 < 10.8 < high
    # a series of several batches stays a plain line
    assert figure_si(_verdict_data([0.83, 1.2], [10.8] * 2, [])).axes[0].get_lines()[
        0
    ].get_marker() in ("None", None, "")


def test_the_delta_figure_says_when_its_batch_is_not_full(dataset_dir: Path) -> None:
    """Batches of 100 over 40 events: the |ΔM| map is of the 40 events there are, and its
    title had called them a "batch of 100"."""
    from service.report import figure_delta

    data = report_data_from_dataset(dataset_dir, batch_sizes=(8, 100))
    assert data.delta is not None and data.delta["events_in_batch"] == N_EVENTS
    fig = figure_delta(data)
    assert fig is not None
    titles = [ax.get_title() for ax in fig.axes]
    assert "(40 events: the batch of 100 is not full yet, cf. Fig. 9)" in " ".join(titles)
    full = report_data_from_dataset(dataset_dir, batch_sizes=(8,))
    fig = figure_delta(full)
    assert fig is not None and "(batch of 8, cf. Fig. 9)" in " ".join(
        ax.get_title() for ax in fig.axes
    )


def test_the_verdict_gives_none_before_any_batch_is_full() -> None:
    """Baseline complete, no batch yet: it had said "every chart in control" while the S.I.
    figure said "No batch yet"."""
    data = _verdict_data([], [], [])
    assert data.verdict() == (
        "No batch is complete yet after 9 events (the baseline is): no chart has a point, so "
        "no verdict."
    )


def test_a_description_that_starts_with_other_digits_is_free_text(
    dataset_dir: Path, tmp_path: Path
) -> None:
    """'² crossings': '²'.isdigit() is True, int('²') a ValueError traceback (exit 1)."""
    odd = tmp_path / "odd"
    odd.mkdir()
    manifest = json.loads((dataset_dir / "manifest.json").read_text())
    manifest["description"] = "² crossings"
    (odd / "manifest.json").write_text(json.dumps(manifest))
    (odd / "events.jsonl").write_text((dataset_dir / "events.jsonl").read_text())
    from service.cli import app

    result = CliRunner().invoke(
        app, ["report", str(odd), str(tmp_path / "odd.html"), "--batch-sizes", "8", "--quiet"]
    )
    assert result.exit_code == 0, result.output
    assert (tmp_path / "odd.html").stat().st_size > 0


@pytest.mark.parametrize("suffix", [".pdf", ".html"])
def test_a_failure_while_drawing_leaves_the_earlier_report_whole(
    report_data: ReportData, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, suffix: str
) -> None:
    """The PDF's summary page was saved before the figures were drawn: a failure in between
    left a half-written file in place of the earlier report."""
    from service import report

    out = tmp_path / f"weekly{suffix}"
    out.write_text("the earlier report")

    def broken(data: Any) -> Any:
        raise RuntimeError("drawing failed")

    monkeypatch.setattr(report, "figure_si", broken)
    with pytest.raises(RuntimeError, match="drawing failed"):
        write_report(report_data, out)
    assert out.read_text() == "the earlier report"
    assert [p.name for p in tmp_path.iterdir()] == [out.name]
    monkeypatch.undo()
    assert write_report(report_data, out) == suffix[1:]
    assert out.read_bytes()[:5].lower() in (b"%pdf-", b"<!doc")


def test_a_single_ewma_batch_draws_its_limit() -> None:
    """One EWMA point (batches of 100 after 200 events) drew the point but not its limit: a
    dotted line of one point without a marker draws nothing."""
    from service.report import figure_si

    data = _verdict_data([0.83, 0.9], [10.8, 10.8], [])
    s = data.series[5]
    s.ewma_sequence, s.ewma_si, s.ewma_limit = [11], [0.5], [4.1]
    [ax] = figure_si(data).axes
    [limit] = [line for line in ax.get_lines() if line.get_label() == "EWMA limit"]
    assert limit.get_marker() not in ("None", None, "")


@pytest.mark.parametrize(
    ("indicator", "named"), [("paper", "maximum of S"), ("improved", "short rows' z² peaks")]
)
def test_the_location_figure_names_what_its_indicator_plots(indicator: str, named: str) -> None:
    """The improved indicator's location (the median of the short rows' peaks) had been
    titled "Location of the maximum of S"."""
    from service.report import figure_location

    data = _verdict_data([0.83, 0.9], [10.8, 10.8], [])
    data.indicator = indicator
    fig = figure_location(data)
    assert named in fig.get_suptitle()
