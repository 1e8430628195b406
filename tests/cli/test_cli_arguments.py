"""CLI sizes are checked by argparse before any work starts: impossible values exit 2 naming the option."""
from __future__ import annotations

import argparse
import os

import pytest
import torch

from pfp_rl.cli import main
from pfp_rl.cli.arguments import non_negative_int, positive_float, positive_int, writable_folder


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
    (["train", "--data", "d", "--out", "o", "--forecast-reserve", "0"], "--forecast-reserve"),
    (["demo", "--train-minutes", "-5"], "--train-minutes"),
    (["drive", "--policy", "expert", "--max-steps", "0"], "--max-steps"),
    (["imitate", "--data", "d", "--out", "o", "--lr", "0"], "--lr"),
    (["fit-forecast", "--data", "d", "--out", "o", "--members", "0"], "--members"),
    (["fit-forecast", "--data", "d", "--out", "o", "--top-speed", "-3"], "--top-speed"),
])
def test_impossible_sizes_exit_2_naming_the_option(argv, option, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    assert option in capsys.readouterr().err


@pytest.mark.parametrize("argv", [
    ["train", "--data", "d", "--out", "FILE"],
    ["eval", "--checkpoint", "pfp_rl/assets/cpu.pt", "--data", "d", "--out", "FILE"],
    ["visualize", "--checkpoint", "pfp_rl/assets/cpu.pt", "--data", "d", "--out", "FILE"],
    ["demo", "--out", "FILE"],
    ["drive", "--policy", "expert", "--video", "FILE"],
    ["collect", "--scenario", "highway", "--episodes", "1", "--out", "FILE"],
    ["fit-forecast", "--checkpoint", "pfp_rl/assets/cpu.pt", "--data", "d", "--out", "FILE"],
])
def test_an_out_that_is_a_file_exits_2_before_any_work(argv, tmp_path, capsys):
    # issue 14: these gave tracebacks, some after all the work
    file = tmp_path / "a_file"
    file.write_text("not a folder")
    assert main([str(file) if a == "FILE" else a for a in argv]) == 2
    err = capsys.readouterr().err
    assert "is a file" in err and "Traceback" not in err


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_an_unwritable_out_exits_2(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    assert main(["drive", "--policy", "expert", "--video", str(locked / "videos")]) == 2
    assert "cannot be written" in capsys.readouterr().err


@pytest.mark.parametrize("device, match", [("potato", "not a device torch knows"), ("cuda:7", "CUDA")])
def test_a_device_this_machine_lacks_exits_2(device, match, capsys):
    if device.startswith("cuda") and torch.cuda.device_count() > 7:
        pytest.skip("this machine has 8 GPUs")
    assert main(["eval", "--checkpoint", "pfp_rl/assets/cpu.pt", "--data", "d", "--device", device]) == 2
    assert match in capsys.readouterr().err


def test_writable_folder_creates_and_checks(tmp_path):
    assert writable_folder(tmp_path / "a" / "b", "--out").is_dir()
    assert list((tmp_path / "a" / "b").iterdir()) == []  # the probe leaves nothing behind
