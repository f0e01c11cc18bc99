"""The README's library example runs as written (pasted into a file)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def library_example() -> str:
    readme = (REPO / "README.md").read_text()
    section = readme[readme.index("## The engine as a library"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_library_example_runs_as_written(tmp_path):
    script = tmp_path / "example.py"
    script.write_text(library_example())
    done = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("HordePipeline(108 sensors, 4000 prototypes / 128 active, tidbd")
