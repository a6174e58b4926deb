"""The Python examples in docs/ run as written (docs that cannot drift)."""

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"


def python_blocks(name: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", (DOCS / name).read_text(), re.S)


@pytest.mark.parametrize("name", ["api.md", "extending.md", "safety_spacecraft.md"])
def test_python_examples_run(name):
    blocks = python_blocks(name)
    assert blocks, f"{name} has no Python example"
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, f"docs/{name}", "exec"), namespace)  # noqa: S102
