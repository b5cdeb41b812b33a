"""The dashboard in a real browser: headless Chromium (the Debian package) driven by Playwright,
against a real uvicorn filled by a replay of a small simulated scoured dataset.

Checks that the charts hold data (points in every uPlot, non-blank heat maps), that an alarm
raised by events replayed after the page loaded appears without a reload, and that
acknowledging it from the page works. Screenshots go to ``test-artifacts/dashboard/``.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from dashboard_live import (
    ARTIFACTS,
    BRIDGE_SETTINGS,
    FIRST_PART,
    SCENARIO,
    LiveService,
    bare_service,
    dataset_events,
    live_service,
    make_dataset,
    registration,
)

CHROMIUM = Path("/usr/bin/chromium")
LAUNCH_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-quic",
    "--no-first-run",
    "--disable-component-update",
    "--disable-sync",
]

pytestmark = pytest.mark.slow


def _require_chromium() -> None:
    if CHROMIUM.exists():
        return
    message = f"{CHROMIUM} is missing (apt-get install chromium chromium-driver; `make test` does)"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(message + " -- CI=true: the browser tests must run")
    pytest.skip(message + " -- the dashboard browser tests are SKIPPED")


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveService]:
    data = make_dataset(tmp_path_factory.mktemp("dashboard-data"))
    with live_service(data, tmp_path_factory.mktemp("dashboard-db")) as svc:
        yield svc


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    _require_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=LAUNCH_ARGS)
        try:
            yield b
        finally:
            b.close()


def _shot(page: Any, name: str) -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    return path


def _login(browser: Any, service: LiveService, role: str, next_path: str) -> Any:
    context = browser.new_context(viewport={"width": 1400, "height": 900})
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(service.url + next_path)
    assert "/login" in page.url  # no cookie yet: the page sends the browser to the form
    page.fill("#token", service.tokens[role])
    page.click("button[type=submit]")
    page.wait_for_url(service.url + next_path)
    page.wait_for_selector("body[data-ready='1']", timeout=60_000)
    page.js_errors = errors  # type: ignore[attr-defined]
    return page


def _canvas_stats(page: Any, selector: str) -> dict[str, float]:
    """Distinct colours and luminance spread of a canvas (blank -> 1 colour)."""
    return dict(
        page.eval_on_selector(
            selector,
            """c => { const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                const seen = new Set(); let s = 0, s2 = 0, n = 0;
                for (let i = 0; i < d.length; i += 16) {
                  const l = 0.3 * d[i] + 0.6 * d[i + 1] + 0.1 * d[i + 2];
                  s += l; s2 += l * l; n++; seen.add((d[i] << 16) | (d[i + 1] << 8) | d[i + 2]);
                }
                return {colours: seen.size, sd: Math.sqrt(s2 / n - (s / n) ** 2)}; }""",
        )
    )


def _events_excluded(service: LiveService, bid: str) -> int:
    """How many trains the bridge has left out of its batches so far (status)."""
    with service.client("read") as c:
        return int(c.get(f"/v1/bridges/{bid}").json()["events_excluded"])


def test_dashboard_shows_figures_live_alarm_and_ack(browser: Any, service: LiveService) -> None:
    bid = service.bridge_id
    # --- the bridges list
    page = _login(browser, service, "admin", "/")
    row = page.wait_for_selector(f"#bridges tr[data-bridge-id='{bid}']")
    text = row.inner_text()
    assert "established" in text and str(FIRST_PART) in text
    assert page.locator("#alarms tr[data-alarm-id]").count() == 0
    _shot(page, "01-bridges")

    # --- the bridge page: every chart holds data
    page.goto(f"{service.url}/bridges/{bid}")
    page.wait_for_selector("body[data-ready='1']", timeout=60_000)
    page.wait_for_selector("#baseline-heat[data-rendered='1']", timeout=60_000)
    page.wait_for_selector("#delta-heat[data-rendered='1']", timeout=60_000)
    excluded = _events_excluded(service, bid)
    for b in (25, 10):
        for kind in ("si", "loc"):
            n = int(page.get_attribute(f"#{kind}-{b}", "data-points") or 0)
            # batch b: one point per event from the baseline's last event on, but for the
            # trains left out of the batches (speed outside the baseline's)
            assert n >= FIRST_PART - SCENARIO.baseline_events - excluded, (kind, b, n)
        drawn = page.evaluate(
            f"() => window.scourwatch.charts['si-{b}'].data[1].filter(v => v > 0).length"
        )
        assert drawn >= FIRST_PART - SCENARIO.baseline_events - excluded
    for canvas in ("#baseline-heat", "#delta-heat"):
        stats = _canvas_stats(page, canvas)
        assert stats["colours"] > 50 and stats["sd"] > 10, (canvas, stats)
    assert "No open alarm" in page.inner_text("#verdict")
    page.evaluate("() => { window.__sameDocument = 'yes'; }")
    _shot(page, "02-bridge-before-scour-detected")

    # --- the rest of the dataset arrives while the page is open: an alarm appears live
    errors: list[BaseException] = []

    def feed() -> None:
        try:
            service.post_live(service.dataset.part2)
        except BaseException as exc:  # reported below
            errors.append(exc)

    t = threading.Thread(target=feed)
    t.start()
    page.wait_for_selector("#alarms tr[data-alarm-id][data-status='firing']", timeout=120_000)
    t.join(timeout=120)
    assert not errors, errors
    service.wait_processed(SCENARIO.n_events)
    assert page.evaluate("() => window.__sameDocument") == "yes"  # no reload happened
    page.wait_for_function(
        "() => document.querySelector('#verdict').className.includes('alarm')", timeout=30_000
    )
    verdict = page.inner_text("#verdict")
    assert "Scour suspected" in verdict
    excluded = _events_excluded(service, bid)
    page.wait_for_function(
        f"() => +document.querySelector('#si-25').dataset.points >= "
        f"{SCENARIO.n_events - SCENARIO.baseline_events - excluded}",
        timeout=30_000,
    )
    page.wait_for_timeout(1500)  # the next refresh redraws the |ΔM| map of the newest batch
    _shot(page, "03-bridge-alarm-live")

    # --- acknowledge from the page
    firing = page.locator("#alarms tr[data-status='firing']").first
    alarm_id = int(firing.get_attribute("data-alarm-id") or 0)
    firing.locator("button[data-action='ack']").click()
    page.wait_for_selector(
        f"#alarms tr[data-alarm-id='{alarm_id}'][data-status='acknowledged']", timeout=30_000
    )
    with service.client("read") as c:
        doc = c.get(f"/v1/alarms/{alarm_id}").json()
    assert doc["status"] == "acknowledged"
    assert doc["acknowledged_by"] == "test-admin"
    acked = page.locator(f"#alarms tr[data-alarm-id='{alarm_id}'] td.status")
    assert acked.inner_text() == "acknowledged by test-admin"
    _shot(page, "04-bridge-acknowledged")
    # --- resolve one never acknowledged: the row names who resolved it (it had said only
    # "resolved", the name shown only after an acknowledgement)
    other = page.locator("#alarms tr[data-status='firing']")
    assert other.count() >= 1, page.inner_text("#alarms")
    other_id = int(other.first.get_attribute("data-alarm-id") or 0)
    other.first.locator("button[data-action='resolve']").click()
    resolved = f"#alarms tr[data-alarm-id='{other_id}'][data-status='resolved']"
    page.wait_for_selector(resolved, timeout=30_000)
    with service.client("read") as c:
        doc = c.get(f"/v1/alarms/{other_id}").json()
    assert (doc["acknowledged_by"], doc["resolved_by"]) == (None, "test-admin"), doc
    assert page.inner_text(f"{resolved} td.status") == "resolved by test-admin"
    assert page.js_errors == []  # type: ignore[attr-defined]
    page.context.close()


def test_read_role_sees_no_actions_and_cannot_ack(browser: Any, service: LiveService) -> None:
    page = _login(browser, service, "read", f"/bridges/{service.bridge_id}")
    page.wait_for_selector("#delta-heat[data-rendered='1']", timeout=60_000)
    assert page.locator("button[data-action]").count() == 0
    status = page.evaluate(
        """async () => (await fetch('/v1/alarms/1/ack', {method: 'POST',
             headers: {'X-Scourwatch-Dashboard': '1', 'Content-Type': 'application/json'},
             body: '{}'})).status"""
    )
    assert status == 403
    # without the dashboard header the cookie does not count for a POST (CSRF)
    status = page.evaluate("async () => (await fetch('/v1/alarms/1/ack', {method: 'POST'})).status")
    assert status == 401
    _shot(page, "05-bridge-read-role")
    page.context.close()


def test_login_refuses_bad_and_ingest_tokens(service: LiveService) -> None:
    with httpx.Client(base_url=service.url, timeout=30) as c:
        r = c.get("/", headers={"Accept": "text/html"})
        assert r.status_code == 303 and r.headers["location"].startswith("/login?next=")
        assert c.get("/", headers={"Accept": "application/json"}).status_code == 401
        r = c.post("/login", data={"token": "sw_nope", "next": "/"})
        assert r.status_code == 401 and "unknown or revoked token" in r.text
        r = c.post("/login", data={"token": service.tokens["ingest"], "next": "/"})
        assert r.status_code == 401 and "ingest" in r.text
        r = c.post("/login", data={"token": service.tokens["read"], "next": "//evil.example/"})
        assert r.status_code == 303 and r.headers["location"] == "/"
        cookie = r.headers["set-cookie"].lower()
        assert "httponly" in cookie and "samesite=strict" in cookie


def test_report_from_the_service(service: LiveService, tmp_path: Path) -> None:
    from service.report import report_data_from_api, write_report

    data = report_data_from_api(service.url, service.bridge_id, token=service.tokens["read"])
    with service.client("read") as c:
        bridge = c.get(f"/v1/bridges/{service.bridge_id}").json()
        alarms = c.get("/v1/dashboard/alarms").json()["alarms"]
    assert (
        data.events_processed == bridge["events_processed"] == bridge["processed_through_sequence"]
    )
    assert sorted(data.series) == [10, 25]
    assert len(data.alarms) == len(alarms)
    assert data.baseline is not None and data.delta is not None
    assert data.delta["batch_size"] == 25
    # Fig. 13 names the estimator as a report from the dataset does (it had said only
    # "estimated" from the service, "estimated (sleeper-passing line)" from the dataset)
    from service.report import figure_baseline

    estimator = (bridge["bridge_ends"] or {}).get("estimator")
    named = {"track-line": "sleeper-passing line", "moduli-box": "box fit"}[estimator]
    fig = figure_baseline(data)
    assert fig is not None and named in fig.axes[0].get_title()
    out = tmp_path / "service.html"
    assert write_report(data, out) == "html"
    assert out.read_text().count("data:image/png") == 4
    # a read token is needed: without one the service refuses and the report says why
    from service.report import ReportError

    with pytest.raises(ReportError, match="HTTP 401"):
        report_data_from_api(service.url, service.bridge_id, token=None)


def test_figure_routes(service: LiveService) -> None:
    bid = service.bridge_id
    with service.client("read") as c:
        bl = c.get(f"/v1/bridges/{bid}/baseline/moduli").json()
        m = bl["mean_moduli"]
        assert len(m) == len(bl["frequencies_hz"]) and len(m[0]) == len(bl["positions_m"])
        assert bl["baseline_events"] == SCENARIO.baseline_events
        # the estimated bridge lies inside the recorded distance and is as long as the bridge
        assert 0 < bl["bridge_start_m"] < bl["bridge_end_m"] < bl["positions_m"][-1]
        assert abs(bl["bridge_end_m"] - bl["bridge_start_m"] - bl["length_m"]) < 1.0
        d = c.get(f"/v1/bridges/{bid}/delta-moduli", params={"batch_size": 10}).json()
        assert d["events_in_batch"] == 10 and d["last_sequence"] - d["first_sequence"] == 9
        dm = d["delta_moduli"]
        assert len(dm) == len(d["frequencies_hz"]) and len(dm[0]) == len(d["positions_m"])
        assert min(min(r) for r in dm) >= 0 and len(d["profile"]) == len(d["profile_positions_m"])
        r = c.get(f"/v1/bridges/{bid}/delta-moduli", params={"batch_size": 7})
        assert r.status_code == 422 and r.json()["errors"][0]["field"] == "batch_size"
        assert c.get("/v1/bridges/nope/baseline/moduli").status_code == 404
        listed = c.get("/v1/dashboard/bridges").json()["bridges"]
        assert [b["id"] for b in listed] == [bid]
        assert listed[0]["last_event"]["sequence"] == listed[0]["max_sequence"]
        with service.client("ingest") as ci:
            assert ci.get(f"/v1/bridges/{bid}/baseline/moduli").status_code == 403


def test_login_works_at_a_host_name_that_is_not_loopback(
    browser: Any, service: LiveService
) -> None:
    """At http://NAME (a LAN host, a compose service) Chromium sends no Sec-Fetch-Site, and
    under 'Referrer-Policy: no-referrer' its same-origin login post said 'Origin: null': the
    login-CSRF check refused every login there (403). A cross-site form is still refused."""
    port = service.url.rsplit(":", 1)[1]
    site = f"http://scour.test:{port}"
    args = [*LAUNCH_ARGS, "--host-resolver-rules=MAP scour.test 127.0.0.1, MAP evil.test 127.0.0.1"]
    # another Chromium of the same Playwright (one per thread): the name is resolved at launch
    b = browser.browser_type.launch(executable_path=str(CHROMIUM), args=args)
    try:
        page = b.new_context().new_page()
        page.goto(f"{site}/login")
        page.fill("#token", service.tokens["read"])
        page.click("button[type=submit]")
        page.wait_for_url(f"{site}/")
        page.wait_for_selector("body[data-ready='1']", timeout=60_000)
        # another site's form posting a token to the login: refused, no cookie
        other = b.new_context().new_page()
        other.goto(f"http://evil.test:{port}/login")  # any page of another origin
        other.set_content(
            f'<form method="post" action="{site}/login"><input name="token" '
            f'value="{service.tokens["read"]}"></form>'
        )
        with other.expect_navigation():
            other.eval_on_selector("form", "f => f.submit()")
        assert "refused" in other.content()
        assert not [c for c in other.context.cookies() if c["name"] == "scourwatch_token"]
    finally:
        b.close()


def test_a_report_from_the_service_leaves_out_batch_sizes_without_points(
    service: LiveService,
) -> None:
    """Batches of 150 after 140 events have no point on either chart yet: the report from the
    service drew an empty, mislabelled panel for them (x axis -0.04 to 0.04); the report from a
    dataset leaves such a size out."""
    from service.cli_server import replay
    from service.report import report_data_from_api

    manifest = json.loads((service.dataset.full / "manifest.json").read_text())
    body = registration(
        manifest,
        batch_sizes=[150, 10],
        target_arl_trains=200.0,
        engine_options={"calibration_stream_events": 600, "calibration_replicates": 1},
    )
    with service.client("admin") as c:
        r = c.put("/v1/bridges/dash-sizes", json=body)
        assert r.status_code == 201, r.text
    stats = replay(
        service.dataset.part1,
        url=service.url,
        token=service.tokens["ingest"],
        bridge_id="dash-sizes",
        register=False,
        batch_events=25,
    )
    assert not stats.rejected
    service.wait_processed(FIRST_PART, timeout_s=180, bridge_id="dash-sizes")
    data = report_data_from_api(service.url, "dash-sizes", token=service.tokens["read"])
    assert sorted(data.series) == [10] and data.series[10].sequence


# ---------------------------------------------------------------------- the page's details
def _open(
    browser: Any, service: LiveService, path: str, *, init_script: str = "", **context: Any
) -> Any:
    """A page at ``path`` with the admin cookie (no login form), recording errors, responses
    of 400 and more (also a missing /favicon.ico) and console errors."""
    ctx = browser.new_context(**{"viewport": {"width": 1400, "height": 900}, **context})
    if init_script:
        ctx.add_init_script(init_script)
    host = service.url.split("//", 1)[1].split(":")[0]
    ctx.add_cookies(
        [
            {
                "name": "scourwatch_token",
                "value": service.tokens["admin"],
                "domain": host,
                "path": "/",
            }
        ]
    )
    page = ctx.new_page()
    page.problems = []  # type: ignore[attr-defined]
    page.on("pageerror", lambda exc: page.problems.append(f"pageerror {exc}"))
    page.on(
        "console",
        lambda m: m.type == "error" and page.problems.append(f"console {m.text}"),
    )
    page.on(
        "response",
        lambda r: r.status >= 400 and page.problems.append(f"HTTP {r.status} {r.url}"),
    )
    page.goto(service.url + path)
    page.wait_for_selector("body[data-ready='1']", timeout=60_000)
    return page


def _next_refresh(page: Any, route: str) -> None:
    """Wait for the page's next periodic read of ``route`` (every 4 s) and its handling."""
    with page.expect_response(lambda r: route in r.url, timeout=20_000):
        pass
    page.wait_for_timeout(500)


def _alarms(service: LiveService, bid: str) -> list[dict[str, Any]]:
    with service.client("read") as c:
        return list(c.get("/v1/dashboard/alarms", params={"bridge_id": bid}).json()["alarms"])


def _contrast(rgb: str, background: tuple[int, int, int] = (255, 255, 255)) -> float:
    """WCAG contrast of a CSS ``rgb(r, g, b)`` colour against ``background``."""

    def lum(c: tuple[int, ...]) -> float:
        v = [x / 255 for x in c]
        v = [x / 12.92 if x <= 0.03928 else ((x + 0.055) / 1.055) ** 2.4 for x in v]
        return 0.2126 * v[0] + 0.7152 * v[1] + 0.0722 * v[2]

    fg = tuple(int(x) for x in rgb[rgb.index("(") + 1 : rgb.index(")")].split(",")[:3])
    hi, lo = sorted((lum(fg), lum(background)), reverse=True)
    return (hi + 0.05) / (lo + 0.05)


def test_bridge_page_charts_markers_labels_and_alarm_table(
    browser: Any, service: LiveService
) -> None:
    """After the live alarms of the first test: the first chart of each figure was twice too
    wide (sized while alone in its grid), two alarms of one batch size at one event drew one
    marker, the canvases, charts and the batch-size select had no accessible name, the pier
    advice was only a tooltip, Fig. 13's heading said "estimated" always, and the
    acknowledged status (#ef6c00) was 3.1:1 on white."""
    bid = service.bridge_id
    alarms = _alarms(service, bid)
    assert alarms, "the first test raises the alarms"
    page = _open(browser, service, f"/bridges/{bid}")
    page.wait_for_selector("#delta-heat[data-rendered='1']", timeout=60_000)
    # every chart fits its cell of the grid
    widths = page.evaluate(
        """() => [...document.querySelectorAll('.chart')].map(c => [c.id, c.clientWidth,
             c.querySelector('.uplot').offsetWidth])"""
    )
    for name, cell, plot in widths:
        assert plot <= cell, (name, cell, plot)
        assert plot >= cell - 40, (name, cell, plot)
    # one marker per alarm, each on the chart that raised it
    for b in (25, 10):
        data = page.evaluate(f"() => window.scourwatch.charts['si-{b}'].data")
        xs = set(data[0])
        own = [
            a
            for a in alarms
            if int(a["labels"]["batch_size"]) == b
            and a["labels"]["indicator"] == "improved"
            and a["raised_at_sequence"] in xs
        ]
        markers = sum(v is not None for series in data[5:] for v in series)
        assert markers == len(own), (
            b,
            markers,
            [(a["labels"], a["raised_at_sequence"]) for a in own],
        )
    # names for what is not text
    for canvas in ("#baseline-heat", "#delta-heat"):
        assert page.get_attribute(canvas, "role") == "img"
        assert len(page.get_attribute(canvas, "aria-label") or "") > 20
    for b in (25, 10):
        label = page.get_attribute(f"#si-{b}", "aria-label") or ""
        assert page.get_attribute(f"#si-{b}", "role") == "img" and f"batches of {b}" in label
        assert f"batches of {b}" in (page.get_attribute(f"#loc-{b}", "aria-label") or "")
    assert page.get_by_role("combobox", name="Batch size of the |ΔM| map").count() == 1
    assert page.get_attribute("#verdict", "aria-live") == "polite"
    assert page.get_attribute("#alarm-news", "aria-live") == "polite"
    # the given/estimated bridge ends of Fig. 13
    assert "estimated bridge ends" in page.inner_text("section.figure.two h2")
    # the table is the API's: location, and the pier advice as text
    _next_refresh(page, f"/v1/bridges/{bid}/indicator")
    for a in alarms:
        cell = page.inner_text(f"#alarms tr[data-alarm-id='{a['id']}'] td:nth-child(5)")
        assert f"max at {a['location_m']:.1f} m" in cell, (cell, a["location_m"])
        if a["annotations"].get("inspect"):
            assert "Inspect " + a["annotations"]["inspect"] in cell
    acked = page.locator("#alarms td.status-acknowledged")
    assert acked.count() >= 1
    colour = acked.first.evaluate("e => getComputedStyle(e).color")
    assert _contrast(colour) >= 4.5, colour
    assert page.problems == []  # type: ignore[attr-defined]
    page.context.close()


def test_index_keeps_focus_and_rows_over_refreshes(browser: Any, service: LiveService) -> None:
    """The bridges and alarm tables were rebuilt every 4 s: the focused link or button lost
    focus (keyboard users went back to the top) and a new alarm's highlight was cut short."""
    page = _open(browser, service, "/")
    page.wait_for_selector("#alarms tr[data-alarm-id]")
    page.focus(f"#bridges tr[data-bridge-id='{service.bridge_id}'] a")
    page.evaluate(
        """() => { window.__focused = document.activeElement;
                   window.__rows = [...document.querySelectorAll('#alarms tr, #bridges tr')]; }"""
    )
    _next_refresh(page, "/v1/dashboard/bridges")
    _next_refresh(page, "/v1/dashboard/bridges")
    assert page.evaluate("() => document.activeElement === window.__focused")
    assert page.evaluate("() => window.__rows.every(r => r.isConnected)")
    # a button of an alarm row keeps the focus too, and Tab goes on from it
    button = page.locator("#alarms button[data-action='resolve']").first
    button.focus()
    page.evaluate("() => { window.__focused = document.activeElement; }")
    _next_refresh(page, "/v1/dashboard/bridges")
    assert page.evaluate("() => document.activeElement === window.__focused")
    assert page.evaluate("() => document.activeElement.dataset.action") == "resolve"
    assert page.problems == []  # type: ignore[attr-defined]
    page.context.close()


def test_phone_width_layout(browser: Any, service: LiveService) -> None:
    """At 375 px the charts spilled out of their cards (a 560 px column, 420 px charts) and
    the tables widened the page."""
    phone: dict[str, Any] = {"viewport": {"width": 375, "height": 800}, "device_scale_factor": 2}
    for path in ("/", f"/bridges/{service.bridge_id}"):
        page = _open(browser, service, path, **phone)
        if path != "/":
            page.wait_for_selector("#delta-heat[data-rendered='1']", timeout=60_000)
        assert page.evaluate("() => document.documentElement.scrollWidth") <= 375, path
        spill = page.evaluate(
            """() => [...document.querySelectorAll('.chart, canvas.heat')].filter(e => {
                 const r = e.getBoundingClientRect(), s = e.closest('section')
                   .getBoundingClientRect();
                 const u = e.querySelector('.uplot'), w = u ? u.getBoundingClientRect() : r;
                 return r.left < s.left || w.right > s.right + 0.5; }).map(e => e.id)"""
        )
        assert spill == [], (path, spill)
        _shot(page, "06-phone" + ("-bridge" if path != "/" else "-index"))
        page.context.close()


# ---------------------------------------------------------------------- bridges of their own
#: a short gap timeout: sequences 5 and 6 of the bridge "thirds" are declared lost after 2 s
SPARE_GAP_S = 2.0
FAST = {"calibration_stream_events": 600, "calibration_replicates": 1}


def _body(name: str, spans: list[float], **settings: Any) -> dict[str, Any]:
    piers = list(itertools.accumulate(spans))[:-1]
    return {"name": name, "spans_m": spans, "pier_positions_m": piers, **settings}


@pytest.fixture(scope="module")
def spare(service: LiveService, tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveService]:
    """A second service (gap timeout 2 s) with bridges of its own: "thirds" (piers at 33.33 m
    and 66.67 m, sequences 5 and 6 lost, 30 events), "collecting" (30 of its 100 baseline
    events) and "nopier" (one span, registered only: its test posts the events)."""
    data = service.dataset
    with bare_service(
        data, tmp_path_factory.mktemp("dashboard-spare"), gap_timeout_s=SPARE_GAP_S
    ) as svc:
        answer = json.loads((data.answer / "answer.json").read_text())
        bodies = {
            "thirds": _body(
                "Thirds",
                [100 / 3] * 3 + [20.0],
                baseline_events=20,
                batch_sizes=[5],
                engine_options=FAST,
            ),
            "collecting": _body(
                "Collecting", [20.0] * 6, baseline_events=100, batch_sizes=[25, 10]
            ),
            "nopier": _body(
                "Single span",
                [120.0],
                baseline_events=SCENARIO.baseline_events,
                bridge_start_m=answer["bridge_start_m"],
                **BRIDGE_SETTINGS,
            ),
        }
        with svc.client("admin") as c:
            for bid, body in bodies.items():
                r = c.put(f"/v1/bridges/{bid}", json=body)
                assert r.status_code == 201, r.text
        thirds = [
            e for e in dataset_events(data.part1, "thirds")[:30] if e["sequence"] not in (5, 6)
        ]
        svc.post_events("thirds", thirds)
        svc.post_events("collecting", dataset_events(data.part1, "collecting")[:30])
        svc.wait_processed(30, bridge_id="thirds")
        yield svc


def test_lost_sequences_pier_labels_and_page_furniture(browser: Any, spare: LiveService) -> None:
    """The bridges list said 30 events processed where 28 were (sequences 5 and 6 lost), the
    location chart labelled a pier "pier 1 (33.333333333333336 m)", the 404 page said
    "connecting" forever, and every page's /favicon.ico was a 404."""
    with spare.client("read") as c:
        doc = c.get("/v1/bridges/thirds").json()
    assert (doc["events_processed"], doc["processed_through_sequence"]) == (28, 30)
    page = _open(browser, spare, "/")
    cells = page.locator("#bridges tr[data-bridge-id='thirds'] td")
    assert cells.nth(3).inner_text() == "28"
    page.context.close()

    page = _open(browser, spare, "/bridges/does-not-exist")
    assert page.locator("#live").count() == 0
    assert "unknown bridge" in page.inner_text("#verdict")
    page.problems.clear()  # type: ignore[attr-defined]  # the 404 document itself
    page.context.close()

    ctx = browser.new_context()
    login = ctx.new_page()
    failed: list[str] = []
    login.on("response", lambda r: failed.extend([r.url] if r.status >= 400 else []))
    login.goto(spare.url + "/login")
    login.wait_for_timeout(500)
    assert failed == [], failed
    ctx.close()

    # every text drawn on the canvases, recorded from the page's start
    record = """(() => { const texts = window.__texts = [];
        const fill = CanvasRenderingContext2D.prototype.fillText;
        CanvasRenderingContext2D.prototype.fillText = function (t, ...rest) {
          texts.push(String(t)); return fill.call(this, t, ...rest); }; })()"""
    page = _open(browser, spare, "/bridges/thirds", init_script=record)
    page.wait_for_selector("#baseline-heat[data-rendered='1']", timeout=60_000)
    page.wait_for_selector("#loc-5:not([data-points='0'])")
    texts = page.evaluate("() => window.__texts")
    assert "pier 1 (33.33 m)" in texts and "pier 2 (66.67 m)" in texts, texts
    assert not [t for t in texts if re.search(r"\d\.\d{3}", t)], texts
    assert page.evaluate("() => document.querySelectorAll('link[rel=icon]').length") == 1
    assert page.problems == []  # type: ignore[attr-defined]
    page.context.close()


def test_a_bridge_collecting_its_baseline(browser: Any, spare: LiveService) -> None:
    """Its panels were blank without a word, and a resize fetched the baseline and |ΔM| maps
    that do not exist yet (409s in the console)."""
    spare.wait_processed(30, bridge_id="collecting")
    page = _open(browser, spare, "/bridges/collecting")
    waiting = "Waiting for the baseline (30 of 100 events)"
    for selector in ("#si-25 .wait", "#loc-10 .wait", "#baseline-note", "#delta-note"):
        assert waiting in page.inner_text(selector), selector
    page.set_viewport_size({"width": 900, "height": 900})
    page.wait_for_timeout(800)
    page.set_viewport_size({"width": 1300, "height": 900})
    _next_refresh(page, "/v1/bridges/collecting")
    assert waiting in page.inner_text("#baseline-note")
    assert page.problems == []  # type: ignore[attr-defined]
    page.context.close()


def test_a_bridge_without_piers_and_moving_locations(browser: Any, spare: LiveService) -> None:
    """Without piers the banner said "Scour suspected near – since event N" and the Where cell
    "–"; and the table kept the location an alarm was raised with, the feed saying nothing
    when the location moves without naming another pier (never, without piers)."""
    page = _open(browser, spare, "/bridges/nopier")
    with spare.client("read") as c:
        doc = c.get("/v1/bridges/nopier").json()
    assert doc["bridge_ends_method"] == "given"
    data = spare.dataset
    events = dataset_events(data.part1, "nopier") + dataset_events(data.part2, "nopier")
    spare.post_events("nopier", events, batch_events=20)
    spare.wait_processed(SCENARIO.n_events, timeout_s=240, bridge_id="nopier")
    page.wait_for_selector("#alarms tr[data-alarm-id]", timeout=30_000)
    _next_refresh(page, "/v1/bridges/nopier/indicator")
    _next_refresh(page, "/v1/bridges/nopier/indicator")
    alarms = _alarms(spare, "nopier")
    assert alarms and all(a["nearest_pier_m"] is None for a in alarms)
    for a in alarms:
        cell = page.inner_text(f"#alarms tr[data-alarm-id='{a['id']}'] td:nth-child(5)")
        # the API's location now, not the one the alarm was raised with
        assert f"max at {a['location_m']:.1f} m" in cell, (cell, a)
        assert cell == f"max at {a['location_m']:.1f} m from the bridge start", (cell, a)
    raised = min(a["raised_at_sequence"] for a in alarms)
    verdict = page.inner_text("#verdict")
    assert any(
        verdict.startswith(
            f"Scour suspected at {a['location_m']:.1f} m from the bridge start since event "
            f"{raised} "
        )
        for a in alarms
        if a["raised_at_sequence"] == raised
    ), (verdict, alarms)
    assert "given bridge ends" in page.inner_text("section.figure.two h2")
    assert page.problems == []  # type: ignore[attr-defined]
    page.context.close()
