"""The README's self-contained Python example runs as written."""
from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_model_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    examples = [b for b in blocks if "random_batch" in b]  # the ones that need no data on disk
    assert examples, "the README lost its self-contained example"
    for code in examples:
        exec(compile(code, str(README), "exec"), {})
