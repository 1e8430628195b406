"""The opt-in torch.compile path: same parameter names, same values, wired into train()."""
from __future__ import annotations

import copy

import pytest
import torch

from pfp_rl.config import PFPConfig
from pfp_rl.data.synthetic import random_batch
from pfp_rl.models import build_model
from pfp_rl.training.checkpoint import load_model
from pfp_rl.training.compile import compile_model
from pfp_rl.training.loop import train

CFG = PFPConfig.preset("debug")


def test_compiled_decoders_keep_their_names_and_values() -> None:
    torch.manual_seed(0)
    model = build_model(CFG).eval()
    eager = copy.deepcopy(model)
    names = list(model.state_dict())
    compile_model(model, parts=("decoders",))
    assert list(model.state_dict()) == names
    g = torch.randn(2, CFG.dynamics.out_channels, *CFG.feature_size)
    with torch.no_grad():
        for ours, reference in zip(model.parts["decoders"](g), eager.parts["decoders"](g)):
            torch.testing.assert_close(ours, reference, rtol=1e-4, atol=1e-4)


def test_unknown_parts_are_named() -> None:
    deterministic = build_model(CFG.replace(distribution={"probabilistic": False}))
    with pytest.raises(ValueError, match=r"\['present'\]"):
        compile_model(deterministic, parts=("present",))
    with pytest.raises(ValueError, match="wheels"):
        compile_model(deterministic, parts=("wheels",))


def test_train_compiles_when_asked_and_its_checkpoint_loads_uncompiled(tmp_path, monkeypatch) -> None:
    compiled = []

    def control_only(model):  # the whole model takes minutes to compile on CPU; one part shows the wiring
        compiled.append(model)
        return compile_model(model, parts=("control",))

    monkeypatch.setattr("pfp_rl.training.loop.compile_model", control_only)
    config = CFG.replace(train={"steps": 2, "checkpoint_every": 2, "eval_every": 2})
    result = train(config, sample=lambda: random_batch(config, config.train.batch_size), out=tmp_path / "run",
                   progress=False, device="cpu", tensorboard=False, compile=True)
    assert len(compiled) == 1 and result.step == 2
    reloaded = load_model(result.checkpoint)
    assert list(reloaded.state_dict()) == list(compiled[0].state_dict())
