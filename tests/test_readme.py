"""The README's Python examples run as written, in order, in one empty folder (as from a fresh checkout)."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_examples_run_in_order_from_an_empty_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert not any(tmp_path.iterdir())
    for index, block in enumerate(BLOCKS):
        exec(compile(block, f"README.md[python block {index}]", "exec"), {"__name__": "readme"})
    assert (tmp_path / "d" / "plate_train.h5").is_file() and (tmp_path / "prediction.png").is_file()


def test_readme_has_examples_and_the_ci_command():
    assert len(BLOCKS) >= 3
    ci = (README.parent / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert ci in README.read_text(), "the README's test command must be exactly what .ci/run runs"
