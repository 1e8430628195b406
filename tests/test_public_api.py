"""The curated public API resolves, and ``import pfp_rl`` stays light."""
from __future__ import annotations

import importlib
import subprocess
import sys
import types
from pathlib import Path

import pytest

import pfp_rl
import pfp_rl.envs


@pytest.mark.parametrize("name", pfp_rl.__all__)
def test_every_public_name_is_the_object_its_module_defines(name):
    module = importlib.import_module(pfp_rl._EXPORTS[name])
    expected = module if name == "metrics" else getattr(module, name)
    assert getattr(pfp_rl, name) is expected
    assert name == "metrics" or expected.__module__.startswith("pfp_rl.")


PACKAGES = sorted(".".join(("pfp_rl", *p.parent.relative_to(Path(pfp_rl.__file__).parent).parts))
                  for p in Path(pfp_rl.__file__).parent.rglob("__init__.py") if "_EXPORTS" in p.read_text())


def test_every_subpackage_exports_its_public_names():
    # issue 16: one folder per job, each with an __init__ that exports its public names lazily
    folders = {p.parent for p in Path(pfp_rl.__file__).parent.rglob("*.py")} - {Path(pfp_rl.__file__).parent}
    assert len(PACKAGES) >= 10
    names = {".".join(("pfp_rl", *f.relative_to(Path(pfp_rl.__file__).parent).parts)) for f in folders}
    assert names - {"pfp_rl.cli"} <= set(PACKAGES)  # the cli is the pfp-rl command, not an API


@pytest.mark.parametrize("package", PACKAGES)
def test_no_exported_name_is_shadowed_by_a_submodule(package):
    # issue 16: after `import pfp_rl.train`, `pfp_rl.train` was the module, not the function
    module = importlib.import_module(package)
    submodules = {p.stem for p in Path(module.__file__).parent.iterdir() if p.suffix == ".py" or p.is_dir()}
    for name in module.__all__:
        defining = importlib.import_module(module._EXPORTS[name])  # imports the submodule, as a user's code would
        is_module = isinstance(getattr(module, name), types.ModuleType)
        assert is_module or name not in submodules, f"{package}.{name} names both an export and a submodule"
        assert getattr(module, name) is (defining if is_module else getattr(defining, name))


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
