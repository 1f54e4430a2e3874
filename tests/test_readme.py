"""The README's diffrax example runs as printed: Rodas5P in `diffrax.diffeqsolve` with an event."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_diffeqsolve_example_runs():
    text = README.read_text()
    section = text.split("## Rosenbrock solvers in diffrax", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1, "one python example in the section"
    assert "epcjax.Rodas5P()" in blocks[0] and "event=" in blocks[0]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(blocks[0], "README.md", "exec"), {})
    flag, t_event = out.getvalue().split()
    assert flag == "True"  # the event ended the solve
    assert 0.0 < float(t_event) < 1.0
