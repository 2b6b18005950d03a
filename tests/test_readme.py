"""The README's Python example must run as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_example_runs(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "the README has no Python example"
    exec(compile(blocks[0], str(README), "exec"), {"__name__": "readme_example"})
    lines = [line for line in capsys.readouterr().out.splitlines() if "held-out loss" in line]
    assert len(lines) == 2 and lines[-1].startswith("400 frames")
