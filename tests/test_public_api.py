"""The curated public API resolves, and ``import pfp_rl`` stays light."""
from __future__ import annotations

import subprocess
import sys

import pytest

import pfp_rl
import pfp_rl.envs


@pytest.mark.parametrize("name", pfp_rl.__all__)
def test_every_public_name_resolves(name):
    assert getattr(pfp_rl, name) is not None


def test_unknown_name_lists_the_public_ones():
    with pytest.raises(AttributeError, match="public names"):
        pfp_rl.not_a_name  # noqa: B018


def test_import_does_not_load_highway_env():
    code = "import sys, pfp_rl; pfp_rl.PFPConfig; print('highway_env' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"


@pytest.mark.parametrize("name", pfp_rl.envs.__all__)
def test_every_name_pfp_rl_envs_exports_resolves(name):
    # issue 15: `from pfp_rl.envs import make_highway_env` failed, the package exported nothing
    assert getattr(pfp_rl.envs, name) is not None


def test_import_of_pfp_rl_envs_loads_neither_highway_env_nor_torchrl():
    code = "import sys, pfp_rl.envs; print(any(m in sys.modules for m in ('highway_env', 'torchrl')))"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"
