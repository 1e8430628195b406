"""Fixtures shared across the test folders (one folder per subpackage of pfp_rl).

* ``repo``: the repository root.
* ``run_cli``: runs ``pfp-rl ARGS`` in a fresh interpreter, as a user would, and returns the finished
  process (``returncode``, ``stdout``, ``stderr``).
* ``tiny_intersection``: two 6 s intersection episodes at 32x32 (the debug preset's size), collected
  once per test process: cars, the ego, lanes, road and off-road.
"""
from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _torch_threads_restored():
    """Every test starts with this process's torch thread count: a CLI ``main([...])`` run in-process
    sets it (``--threads``), and float results depend on it."""
    import torch

    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def run_cli() -> Callable[..., subprocess.CompletedProcess]:
    def run(*args: str, timeout: float = 300, threads: int = 1, cwd: Path | None = None) -> subprocess.CompletedProcess:
        env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": str(threads)}
        return subprocess.run([sys.executable, "-c", "import sys; from pfp_rl.cli import main; sys.exit(main())",
                               *map(str, args)], env=env, capture_output=True, text=True, timeout=timeout, cwd=cwd)
    return run


@pytest.fixture(scope="session")
def tiny_intersection(tmp_path_factory) -> Path:
    from pfp_rl.data.dataset import collect_expert_data

    path = tmp_path_factory.mktemp("tiny") / "intersection"
    collect_expert_data(path, "intersection", 2, seed=3, image_size=(32, 32), duration=6, progress=False)
    return path
