"""Every ``Examples:`` block in pfp_rl's docstrings runs as written (doctest), except lines marked
``# doctest: +SKIP`` (those need data, a checkpoint on disk or minutes of work)."""
from __future__ import annotations

import doctest
import importlib
from pathlib import Path

import pytest

import pfp_rl

PACKAGE = Path(pfp_rl.__file__).resolve().parent
MODULES = sorted(".".join(("pfp_rl", *p.relative_to(PACKAGE).with_suffix("").parts)).removesuffix(".__init__")
                 for p in PACKAGE.rglob("*.py") if p.name != "__main__.py")


def test_the_examples_are_found():
    finder = doctest.DocTestFinder()
    with_examples = [m for m in MODULES if any(t.examples for t in finder.find(importlib.import_module(m)))]
    assert len(with_examples) >= 20, with_examples


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {name} failed (output above)"
