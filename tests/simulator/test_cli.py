"""The simulator's commands inside the ``scourwatch`` program."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from simulator.cli import app

from .test_bridge import TABLE_2_HZ

runner = CliRunner()


def test_modes_json_reproduces_table_2() -> None:
    result = runner.invoke(app, ["modes", "--spans", "8", "--span-length-m", "20", "--json"])
    assert result.exit_code == 0, result.output
    freqs = json.loads(result.output)["frequencies_hz"]
    assert freqs == pytest.approx(TABLE_2_HZ, rel=0.02)


def test_modes_text_and_scour() -> None:
    result = runner.invoke(app, ["modes", "--pier-m", "60", "--severity", "0.3"])
    assert result.exit_code == 0, result.output
    assert "mode  1:    3.596 Hz" in result.output


def test_simulate_writes_a_dataset(tmp_path: Path) -> None:
    args = [
        "simulate",
        str(tmp_path / "d"),
        "--answer-dir",
        str(tmp_path / "k"),
        "--model",
        "quarter-car",
        "--spans",
        "2",
        "--events",
        "3",
        "--seed",
        "4",
        "--onset",
        "3",
        "--pier-m",
        "20",
        "--baseline-events",
        "2",
        "--workers",
        "1",
        "--quiet",
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    answer = json.loads((tmp_path / "k" / "answer.json").read_text())
    assert answer["onset_sequence"] == 3 and answer["pier_position_m"] == 20.0
    assert (tmp_path / "d" / "events.jsonl.gz").is_file()


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        (["--pier-m", "30", "--onset", "300"], "scour_pier_m"),
        (["--model", "tram"], "model"),
        (["--scenario", "nope"], "scenario"),
    ],
)
def test_bad_input_names_the_field(tmp_path: Path, extra: list[str], field: str) -> None:
    args = ["simulate", str(tmp_path / "d"), "--answer-dir", str(tmp_path / "k"), *extra]
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert field in result.output


def test_simulate_and_play_take_every_scenario_option() -> None:
    """Both commands hand their scenario options to ``build_scenario`` by name."""
    import inspect

    from simulator import cli

    wanted = set(inspect.signature(cli.build_scenario).parameters)
    for command in (cli.simulate, cli.play):
        assert wanted <= set(inspect.signature(command).parameters), command.__name__
