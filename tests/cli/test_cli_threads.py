"""``--threads`` on every sub-command that runs torch, applied with torch.set_num_threads before any work."""
from __future__ import annotations

import pytest
import torch

import pfp_rl.data.dataset
import pfp_rl.evaluation.drive
import pfp_rl.evaluation.evaluate
import pfp_rl.study.demo
import pfp_rl.study.run
import pfp_rl.training.checkpoint
import pfp_rl.training.loop
from pfp_rl.cli import SUBCOMMANDS, main, subcommand_parsers

THREADS = torch.get_num_threads() + 1  # differs from the current count, so setting it shows


class _WorkStarted(Exception):
    """Raised by the stand-in for a command's work, once it has seen the thread count."""


@pytest.fixture
def threads_at_work(monkeypatch):
    """Replace ``module.name`` by a stand-in recording torch's thread count when the command's work starts."""
    seen: list[int] = []
    before = torch.get_num_threads()

    def replace(module, name: str) -> list[int]:
        def work(*args, **kwargs):
            seen.append(torch.get_num_threads())
            raise _WorkStarted

        monkeypatch.setattr(module, name, work)
        return seen

    yield replace
    torch.set_num_threads(before)


def test_every_sub_command_that_runs_torch_has_threads():
    # issue 15: eval, visualize, drive and collect had no --threads
    commands = subcommand_parsers()
    lacking = [name for name, parser in commands.items() if name != "params"
               and "--threads" not in {option for action in parser._actions for option in action.option_strings}]
    assert len(commands) == len(SUBCOMMANDS) and not lacking, lacking


@pytest.mark.parametrize("argv, module, work", [
    (["train", "--data", "d", "--preset", "debug"], pfp_rl.training.loop, "train"),
    (["eval", "--checkpoint", "c.pt", "--data", "d"], pfp_rl.evaluation.evaluate, "evaluate_checkpoint"),
    (["visualize", "--checkpoint", "c.pt", "--data", "d"], pfp_rl.training.checkpoint, "load_model"),
    (["drive", "--policy", "expert"], pfp_rl.evaluation.drive, "drive"),
    (["collect", "--scenario", "highway", "--episodes", "1"], pfp_rl.data.dataset, "collect_expert_data"),
    (["imitate", "--checkpoint", "c.pt", "--data", "d"], pfp_rl.training.checkpoint, "load_model"),
    (["demo", "--quick"], pfp_rl.study.demo, "run_demo"),
])
def test_threads_are_set_before_the_work_starts(argv, module, work, threads_at_work, tmp_path):
    seen = threads_at_work(module, work)
    out = [] if argv[0] == "drive" else ["--out", str(tmp_path / "out")]
    with pytest.raises(_WorkStarted):
        main([*argv, *out, "--threads", str(THREADS)])
    assert seen == [THREADS]


def test_study_passes_threads_to_each_process(monkeypatch):
    settings = []
    monkeypatch.setattr(pfp_rl.study.run, "run_study", lambda s, **kwargs: settings.append(s))
    assert main(["study", "--quick", "--threads", "3"]) == 0 and settings[0].threads == 3
    assert main(["study", "--no-ship", "--threads", "0"]) == 0 and settings[1].threads is None  # torch's default


@pytest.mark.parametrize("value", ["-1", "two", "1.5"])
def test_a_thread_count_that_is_not_a_count_exits_2_naming_the_option(value, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["eval", "--threads", value])
    assert exit_info.value.code == 2 and "--threads" in capsys.readouterr().err
