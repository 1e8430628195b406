"""``pfp-rl params``: counts in a unit that fits the preset, and the README's table is what it prints."""
from __future__ import annotations

from pathlib import Path

from pfp_rl.cli import main
from pfp_rl.cli.params import count_unit, format_count, params_table

README = Path(__file__).resolve().parents[2] / "README.md"


def test_counts_take_the_unit_of_the_table_total():
    assert format_count(1530, count_unit(48_000)) == "1.5k"
    assert format_count(980_000, count_unit(6.3e6)) == "0.98M"
    assert format_count(12, count_unit(12)) == "12"


def test_debug_preset_prints_thousands_not_rows_of_zero_millions(capsys):
    # issue 15: `pfp-rl params --preset debug` printed 0.00M for perception and control
    assert main(["params", "--preset", "debug"]) == 0
    rows = [line.split(" | ") for line in capsys.readouterr().out.splitlines()[2:]]
    assert len(rows) == 6 and all(ours.endswith("k") and float(ours[:-1]) > 0 for _, ours, _ in rows)


def test_the_readme_paper_table_is_what_params_prints():
    assert params_table("paper") in README.read_text()
