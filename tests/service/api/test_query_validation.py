"""Query parameters name what they are wrong about (422), whatever the route: a batch size the
bridge does not compute, an unknown chart; and the dashboard page of an unknown bridge is a
404, not a page that stays on "loading…"."""

from __future__ import annotations

from typing import get_args

import pytest
from api_support import BRIDGE, Api

from service.api.queries import Chart
from service.detection.pipeline import CHARTS

pytestmark = pytest.mark.anyio

PROBLEM = "application/problem+json"


async def _expect_422(api: Api, path: str, field: str) -> None:
    r = await api.client.get(path, headers=api.auth("read"))
    assert r.status_code == 422, (path, r.text)
    assert r.headers["content-type"].startswith(PROBLEM)
    assert field in [e["field"] for e in r.json()["errors"]], r.json()


@pytest.mark.parametrize(
    ("query", "field"),
    [
        ("batch_size=7", "batch_size"),
        ("batch_size=200", "batch_size"),  # the old default; b1 computes 5 and 10
        ("chart=bogus", "chart"),
        ("chart=", "chart"),
        ("indicator=bogus", "indicator"),
        ("batch_size=0", "batch_size"),
    ],
)
async def test_indicator_refuses_what_the_bridge_does_not_compute(
    api: Api, query: str, field: str
) -> None:
    await _expect_422(api, f"/v1/bridges/b1/indicator?{query}", field)


@pytest.mark.parametrize("written", ["5.0", " 5", "5_0", "+5", "٥"])
async def test_integers_in_queries_and_paths_are_digits_only(api: Api, written: str) -> None:
    """Pydantic alone takes "5.0" for 5: a batch size, a page limit or an alarm id written so
    is a 422 naming it, not read as the integer it resembles (resolve on "1.0" had acted on
    alarm 1)."""
    await _expect_422(api, f"/v1/bridges/b1/indicator?batch_size={written}", "batch_size")
    await _expect_422(api, f"/v1/bridges/b1/indicator?after_sequence={written}", "after_sequence")
    await _expect_422(api, f"/v1/bridges/b1/indicator?limit={written}", "limit")
    await _expect_422(api, f"/v1/alarms?limit={written}", "limit")
    before = api.stored_state()
    r = await api.client.post(f"/v1/alarms/{written}/resolve", headers=api.auth())
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "alarm_id", r.text
    assert api.stored_state() == before
    r = await api.client.get("/v1/bridges/b1/indicator?batch_size=5", headers=api.auth("read"))
    assert r.status_code == 200, r.text


async def test_delta_moduli_and_indicator_agree_on_batch_size(api: Api) -> None:
    # delta-moduli answers 409 before the baseline; the batch size is checked first
    await _expect_422(api, "/v1/bridges/b1/delta-moduli?batch_size=7", "batch_size")
    await _expect_422(api, "/v1/bridges/b1/indicator?batch_size=7", "batch_size")


async def test_default_engine_batch_sizes_are_checked_too(api: Api) -> None:
    """A bridge registered without batch_sizes computes the engine's defaults."""
    bridge = {k: v for k, v in BRIDGE.items() if k != "batch_sizes"}
    assert (await api.client.put("/v1/bridges/b2", json=bridge, headers=api.auth())).status_code
    await _expect_422(api, "/v1/bridges/b2/indicator?batch_size=7", "batch_size")
    for query in ("batch_size=20", "batch_size=200", ""):
        r = await api.client.get(f"/v1/bridges/b2/indicator?{query}", headers=api.auth("read"))
        assert r.status_code == 200, r.text


async def test_valid_queries_and_the_default_batch_size(api: Api) -> None:
    r = await api.client.get("/v1/bridges/b1/indicator", headers=api.auth("read"))
    assert r.status_code == 200, r.text
    assert r.json()["batch_size"] == 10  # the largest that b1 computes
    for chart in CHARTS:
        r = await api.client.get(
            f"/v1/bridges/b1/indicator?batch_size=5&chart={chart}", headers=api.auth("read")
        )
        assert r.status_code == 200, r.text
    r = await api.client.get("/v1/bridges/nope/indicator?batch_size=5", headers=api.auth("read"))
    assert r.status_code == 404


def test_the_chart_parameter_lists_the_engine_charts() -> None:
    assert set(get_args(Chart)) == set(CHARTS)


async def test_dashboard_page_of_an_unknown_bridge_is_404(api: Api) -> None:
    html = {**api.auth("read"), "Accept": "text/html"}
    r = await api.client.get("/bridges/nope", headers=html)
    assert r.status_code == 404
    assert r.headers["content-type"].startswith("text/html")
    assert "unknown bridge" in r.text and "loading…" not in r.text
    r = await api.client.get("/bridges/nope", headers=api.auth("read"))
    assert r.status_code == 404 and r.headers["content-type"].startswith(PROBLEM)
    r = await api.client.get("/bridges/b1", headers=html)
    assert r.status_code == 200 and 'data-bridge-id="b1"' in r.text


def _query_routes(api: Api) -> list[tuple[str, str, list[str]]]:
    """(method, path with b1 and alarm 1 filled in, query parameter names) of every operation
    of the OpenAPI document that declares query parameters."""
    out = []
    for path, operations in api.app.openapi()["paths"].items():
        for method, operation in operations.items():
            names = [p["name"] for p in operation.get("parameters", []) if p["in"] == "query"]
            if names:
                filled = path.replace("{bridge_id}", "b1").replace("{alarm_id}", "1")
                out.append((method.upper(), filled, names))
    return out


async def test_a_repeated_query_parameter_is_refused_on_every_route(api: Api) -> None:
    """``?limit=5&limit=500`` had been answered with the last value (which one counts would be
    a guess): a 400 naming the parameter, on every route that declares one, after 401/403."""
    routes = _query_routes(api)
    assert len(routes) >= 4, routes  # the indicator, delta moduli, alarms, the alarm stream…
    before = api.stored_state()
    for method, path, names in routes:
        for name in names:
            query = f"?{name}=1&{name}=2"
            r = await api.client.request(method, path + query, headers=api.auth())
            assert r.status_code == 400, (method, path, name, r.text)
            assert r.headers["content-type"].startswith(PROBLEM)
            assert r.json()["errors"] == [{"field": name, "message": "given more than once"}]
            assert "2 times" in r.json()["detail"]
            # an unauthenticated caller learns nothing about the query
            r = await api.client.request(method, path + query)
            assert r.status_code == 401, (method, path, name, r.text)
    assert api.stored_state() == before


async def test_once_each_and_undeclared_repeats_are_answered(api: Api) -> None:
    r = await api.client.get(
        "/v1/bridges/b1/indicator?batch_size=5&limit=10&_=1&_=2", headers=api.auth("read")
    )
    assert r.status_code == 200, r.text
    r = await api.client.get("/v1/alarms?limit=5&limit=5", headers=api.auth("read"))
    assert r.status_code == 400 and r.json()["errors"][0]["field"] == "limit", r.text
