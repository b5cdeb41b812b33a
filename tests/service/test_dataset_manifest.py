"""``bridge.bridge_start_m`` of a manifest: the JSON Schema and ``service.dataset`` agree on
what is valid, and the analysis geometry carries it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from service.analysis import geometry_from_manifest
from service.dataset import DatasetError, read_manifest

SCHEMA = json.loads(
    (
        Path(__file__).resolve().parents[2]
        / "docs"
        / "schemas"
        / "scour-events-1.manifest.schema.json"
    ).read_text()
)
MANIFEST: dict[str, Any] = {
    "format": "scour-events/1",
    "bridge": {
        "id": "b1",
        "name": "Six-span viaduct",
        "length_m": 120.0,
        "spans_m": [20.0] * 6,
        "pier_positions_m": [20.0, 40.0, 60.0, 80.0, 100.0],
    },
    "baseline_events": 20,
}


def _spans(n: int) -> dict[str, Any]:
    """A bridge of ``n`` spans of 5 m with consistent piers and length."""
    return {
        **MANIFEST["bridge"],
        "length_m": 5.0 * n,
        "spans_m": [5.0] * n,
        "pier_positions_m": [5.0 * k for k in range(1, n)],
    }


def _write(tmp_path: Path, bridge_start: Any, *, present: bool = True) -> Path:
    m = json.loads(json.dumps(MANIFEST))
    if present:
        m["bridge"]["bridge_start_m"] = bridge_start
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    return tmp_path


@pytest.mark.parametrize("value", [0, 0.0, 61.5, 1e4, None])
def test_valid_bridge_start(tmp_path: Path, value: Any) -> None:
    manifest = read_manifest(_write(tmp_path, value))
    jsonschema.Draft202012Validator(SCHEMA).validate(manifest)
    geometry = geometry_from_manifest(manifest)
    assert geometry.bridge_start_m == (None if value is None else float(value))


def test_absent_bridge_start_is_estimated(tmp_path: Path) -> None:
    manifest = read_manifest(_write(tmp_path, None, present=False))
    jsonschema.Draft202012Validator(SCHEMA).validate(manifest)
    assert geometry_from_manifest(manifest).bridge_start_m is None


@pytest.mark.parametrize("value", [-0.5, "61.5", True, [61.5], {"m": 1}])
def test_invalid_bridge_start_is_refused_by_both(tmp_path: Path, value: Any) -> None:
    with pytest.raises(DatasetError) as info:
        read_manifest(_write(tmp_path, value))
    assert info.value.field == "bridge.bridge_start_m"
    assert "field 'bridge.bridge_start_m'" in str(info.value)
    m = json.loads(json.dumps(MANIFEST))
    m["bridge"]["bridge_start_m"] = value
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.Draft202012Validator(SCHEMA).validate(m)


@pytest.mark.parametrize("text", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_bridge_start_is_refused(tmp_path: Path, text: str) -> None:
    m = json.dumps({**MANIFEST, "bridge": {**MANIFEST["bridge"], "bridge_start_m": 0}})
    (tmp_path / "manifest.json").write_text(
        m.replace('"bridge_start_m": 0', f'"bridge_start_m": {text}')
    )
    with pytest.raises(DatasetError) as info:
        read_manifest(tmp_path)
    assert info.value.field == "bridge.bridge_start_m"


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"pier_positions_m": [25.0, 40.0, 60.0, 80.0, 100.0]}, "bridge.pier_positions_m"),
        ({"pier_positions_m": [20.0, 40.0]}, "bridge.pier_positions_m"),
        ({"pier_positions_m": [40.0, 20.0, 60.0, 80.0, 100.0]}, "bridge.pier_positions_m"),
        ({"pier_positions_m": [20.0, 40.0, 60.0, 80.0, 120.0]}, "bridge.pier_positions_m"),
        ({"length_m": 130.0}, "bridge.length_m"),
    ],
)
def test_contradicting_geometry_is_refused(
    tmp_path: Path, change: dict[str, Any], field: str
) -> None:
    """The same rule as ``PUT /v1/bridges``: the piers are the interior span boundaries (as the
    simulator writes them) and ``length_m`` is the sum of the spans."""
    m = json.loads(json.dumps(MANIFEST))
    m["bridge"].update(change)
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError) as info:
        read_manifest(tmp_path)
    assert info.value.field == field


def test_simulated_geometry_is_consistent(tmp_path: Path) -> None:
    """Spans that do not add up exactly in floating point (the simulator's running sums)."""
    m = json.loads(json.dumps(MANIFEST))
    spans = [0.1, 0.2, 0.3, 0.7]
    m["bridge"].update(
        spans_m=spans, pier_positions_m=[0.1, 0.1 + 0.2, 0.1 + 0.2 + 0.3], length_m=sum(spans)
    )
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    assert read_manifest(tmp_path)["bridge"]["spans_m"] == spans


def test_a_bridge_id_with_a_final_newline_is_refused(tmp_path: Path) -> None:
    """``"b1\\n"`` passed the reader (``re.match`` with ``$``), and `replay` then stopped on
    httpx's InvalidURL instead of a dataset error (the JSON Schema's ECMA-262 ``$`` refuses it;
    Python's jsonschema, which searches with ``re``, would not)."""
    m = json.loads(json.dumps(MANIFEST))
    m["bridge"]["id"] = "b1\n"
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError) as info:
        read_manifest(tmp_path)
    assert info.value.field == "bridge.id"


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"bridge": {**MANIFEST["bridge"], "name": "x" * 201}}, "bridge.name"),
        ({"bridge": {**MANIFEST["bridge"], "name": ""}}, "bridge.name"),
        ({"description": 42}, "description"),
        ({"description": None}, "description"),
        ({"bridge": _spans(201)}, "bridge.spans_m"),
        ({"baseline_events": 100_001}, "baseline_events"),
    ],
)
def test_what_the_schema_refuses_the_reader_refuses(
    tmp_path: Path, change: dict[str, Any], field: str
) -> None:
    """A 300-character name and a numeric description were read, analysed and reported; replay
    then failed at the registration (422 naming name)."""
    m = {**json.loads(json.dumps(MANIFEST)), **change}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(m, SCHEMA)
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError) as err:
        read_manifest(tmp_path)
    assert err.value.field == field, err.value


def test_a_name_of_200_characters_and_a_text_description_are_read(tmp_path: Path) -> None:
    m = {
        **json.loads(json.dumps(MANIFEST)),
        "bridge": {**MANIFEST["bridge"], "name": "x" * 200},
        "description": "² crossings",
    }
    jsonschema.validate(m, SCHEMA)
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    assert read_manifest(tmp_path)["bridge"]["name"] == "x" * 200


def test_the_largest_manifest_the_format_allows_is_read_and_registrable(tmp_path: Path) -> None:
    """201 spans had been written by the simulator and passed the schema and the reader; replay
    then failed at the registration (422 naming spans_m). 200 spans and 100 000 baseline events
    pass all three."""
    from service.schemas import BridgeIn

    m = {**json.loads(json.dumps(MANIFEST)), "bridge": _spans(200), "baseline_events": 100_000}
    jsonschema.validate(m, SCHEMA)
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    read = read_manifest(tmp_path)
    bridge = {k: v for k, v in read["bridge"].items() if k != "id"}
    BridgeIn.model_validate({**bridge, "baseline_events": read["baseline_events"]})


@pytest.mark.parametrize(
    ("once", "twice", "path"),
    [
        ('"baseline_events": 20', '"baseline_events": 9, "baseline_events": 20', "baseline_events"),
        ('"id": "b1"', '"id": "b1", "id": "b2"', "bridge.id"),
    ],
)
def test_a_repeated_key_in_the_manifest_is_refused(
    tmp_path: Path, once: str, twice: str, path: str
) -> None:
    """``baseline_events`` twice (9, then 10) was taken as 10 by analyze and replay."""
    doc = json.dumps(MANIFEST)
    assert once in doc
    doc = doc.replace(once, twice)
    (tmp_path / "manifest.json").write_text(doc)
    with pytest.raises(DatasetError) as info:
        read_manifest(tmp_path)
    assert info.value.field == path and "appears twice" in str(info.value)


@pytest.mark.parametrize("bad_name", ["   ", "a\x01b", "tab\there"])
def test_a_blank_or_control_character_name_is_refused_by_schema_and_reader(
    tmp_path: Path, bad_name: str
) -> None:
    """The service refuses such a name (422 naming it): the reader and the schema do too."""
    doc = {**MANIFEST, "bridge": {**MANIFEST["bridge"], "name": bad_name}}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(doc, SCHEMA)
    (tmp_path / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(DatasetError) as info:
        read_manifest(tmp_path)
    assert info.value.field == "bridge.name"


def test_an_ordinary_name_passes_schema_and_reader(tmp_path: Path) -> None:
    doc = {**MANIFEST, "bridge": {**MANIFEST["bridge"], "name": "  Nidelva bru, spor 1 "}}
    jsonschema.validate(doc, SCHEMA)
    (tmp_path / "manifest.json").write_text(json.dumps(doc))
    assert read_manifest(tmp_path)["bridge"]["name"] == "  Nidelva bru, spor 1 "
