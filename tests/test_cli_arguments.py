"""CLI sizes are checked by argparse before any work starts: impossible values exit 2 naming the option."""
from __future__ import annotations

import argparse

import pytest

from pfp_rl.cli import main
from pfp_rl.cli.arguments import non_negative_int, positive_float, positive_int


def test_argument_types_by_hand():
    assert positive_int("3") == 3 and non_negative_int("0") == 0 and positive_float("0.5") == 0.5
    for parse, text in ((positive_int, "0"), (positive_int, "2.5"), (positive_int, "-1"), (non_negative_int, "-1"),
                        (positive_float, "0"), (positive_float, "-3"), (positive_float, "nan"), (positive_float, "fast")):
        with pytest.raises(argparse.ArgumentTypeError, match="expected"):
            parse(text)


@pytest.mark.parametrize("argv, option", [
    (["eval", "--batch-size", "0"], "--batch-size"),
    (["visualize", "--samples", "0"], "--samples"),
    (["visualize", "--sequences", "0"], "--sequences"),
    (["collect", "--scenario", "highway", "--episodes", "1", "--out", "x", "--duration", "0"], "--duration"),
    (["train", "--data", "d", "--out", "o", "--time-budget", "-1"], "--time-budget"),
    (["train", "--data", "d", "--out", "o", "--set", "x.y=1", "--steps", "0"], "--steps"),
    (["demo", "--train-minutes", "-5"], "--train-minutes"),
    (["drive", "--policy", "expert", "--max-steps", "0"], "--max-steps"),
    (["imitate", "--data", "d", "--out", "o", "--lr", "0"], "--lr"),
])
def test_impossible_sizes_exit_2_naming_the_option(argv, option, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    assert option in capsys.readouterr().err
