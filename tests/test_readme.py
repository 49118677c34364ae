"""The README's Python examples run as written (in order, in a folder holding a small generated data set)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from ltsgns_pyro.data.generate import generate_dataset

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("readme")
    generate_dataset("plate", d / "d", sizes=(2, 1, 1), seed=0, workers=1, progress=False)
    return d


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_example_runs(index, workdir, monkeypatch):
    monkeypatch.chdir(workdir)
    exec(compile(BLOCKS[index], f"README.md[python block {index}]", "exec"), {"__name__": "readme"})


def test_readme_has_examples_and_the_ci_command():
    assert len(BLOCKS) >= 3
    ci = (README.parent / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert ci in README.read_text(), "the README's test command must be exactly what .ci/run runs"
