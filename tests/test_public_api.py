"""The curated public API resolves, and ``import pfp_rl`` stays light."""
from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

import pfp_rl
import pfp_rl.envs


SHADOWED = {"visualize"}
"""Functions named like the module that defines them: once ``pfp_rl.training.loop`` (the module) is imported, the
import system sets the package's attribute to the module (issue 16 renames the modules)."""


@pytest.mark.parametrize("name", [
    pytest.param(n, marks=pytest.mark.xfail(strict=True, reason="issue 16: the module shadows the function"))
    if n in SHADOWED else n for n in pfp_rl.__all__
])
def test_every_public_name_is_the_object_its_module_defines(name):
    module = importlib.import_module(pfp_rl._EXPORTS[name])
    expected = module if name == "metrics" else getattr(module, name)
    assert getattr(pfp_rl, name) is expected
    assert name == "metrics" or expected.__module__.startswith("pfp_rl.")


def test_unknown_name_lists_the_public_ones():
    with pytest.raises(AttributeError, match="public names"):
        pfp_rl.not_a_name  # noqa: B018


def test_import_does_not_load_highway_env():
    code = "import sys, pfp_rl; pfp_rl.PFPConfig; print('highway_env' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"


@pytest.mark.parametrize("name", pfp_rl.envs.__all__)
def test_every_name_pfp_rl_envs_exports_is_its_modules(name):
    # issue 15: `from pfp_rl.envs import make_highway_env` failed, the package exported nothing
    assert getattr(pfp_rl.envs, name) is getattr(importlib.import_module(pfp_rl.envs._EXPORTS[name]), name)


def test_import_of_pfp_rl_envs_loads_neither_highway_env_nor_torchrl():
    code = "import sys, pfp_rl.envs; print(any(m in sys.modules for m in ('highway_env', 'torchrl')))"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"
