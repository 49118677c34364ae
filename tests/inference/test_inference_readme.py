"""The README section's code blocks really run (the GMMGuide example in the default suite)."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest

SECTION = Path(__file__).resolve().parents[2] / "inference" / "README_SECTION.md"


def blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", SECTION.read_text(), flags=re.S)


def test_gmm_guide_example_runs_and_recovers_the_line():
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(blocks()[0], "README_SECTION.md", "exec"), {})
    numbers = [float(v) for v in re.findall(r"-?\d+\.\d+", out.getvalue())]
    slope, intercept, elbo = numbers[:3]
    assert abs(slope - 0.5) < 0.05 and abs(intercept + 0.2) < 0.05 and elbo > -5


@pytest.mark.slow
def test_compare_example_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(blocks()[1], "README_SECTION.md", "exec"), scope)
    assert len(scope["rows"]) == 12 and (tmp_path / "runs/compare_example/compare.png").exists()
