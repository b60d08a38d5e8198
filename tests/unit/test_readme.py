"""The README's engine example runs as written and finds the attack it injects."""

import contextlib
import io
import re
from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"


def test_engine_example_runs_and_detects_the_bias():
    text = README.read_text()
    section = text[text.index("## The engine in a few lines") :]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    out = io.StringIO()
    scope: dict = {}
    with contextlib.redirect_stdout(out):
        exec(compile(code, "README.md", "exec"), scope)
    alarms = scope["alarms"]
    assert alarms and min(alarms) >= 701  # no false alarm before the attack (k is 1-based)
    assert len(alarms) >= 90  # the replay is caught on (nearly) every attacked step
    assert "replay" in scope["tests"]
    assert "tau_s = " in out.getvalue()
