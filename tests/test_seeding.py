"""One seeding scheme: the named seed streams live in ``ltsgns_pyro.seeding`` and are distinct."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from inference.rng import derive_seed
from ltsgns_pyro.data.generate import trajectory_seed
from ltsgns_pyro.seeding import TASK_NORMAL_STREAMS, Stream, stream_seed

ROOT = Path(__file__).resolve().parents[1]


def test_streams_are_distinct_and_keep_their_values():
    values = [m.value for m in Stream.__members__.values()]  # includes aliases, if a value were reused
    assert len(values) == len(set(values))
    assert len(set(TASK_NORMAL_STREAMS.values())) == len(TASK_NORMAL_STREAMS)
    # the values are part of the data format (each family's generator_version): the data were made with these
    assert {m.name: m.value for m in Stream} == {
        "TRAJECTORY": 1, "TRAIN_EPOCH": 11, "FIXED_CONTEXT": 12, "TEST_CONTEXT": 13, "CLOUD": 14, "PRIOR": 21,
        "THETA": 31, "PREDICT": 32, "BASELINE": 41,
    }


def test_stream_seed_is_derive_seed_with_the_named_stream():
    assert stream_seed(7, Stream.CLOUD, 3, -1) == derive_seed(7, 14, 3, -1)
    seeds = {stream_seed(0, s, 0) for s in Stream}
    assert len(seeds) == len(Stream)  # same base and keys, another stream: another seed
    assert trajectory_seed(5, "val", 2, 1) == stream_seed(5, Stream.TRAJECTORY, 1, 2, 1) & 0xFFFFFFFF
    draws = [np.random.default_rng(stream_seed(0, s, 0)).random() for s in Stream]
    assert len(set(draws)) == len(draws)
    with pytest.raises(TypeError, match="seeding.Stream member"):
        stream_seed(0, 14, 0)


def test_no_stream_constant_outside_the_seeding_module():
    """``derive_seed`` is called with a named stream only through ``stream_seed`` (no literal streams elsewhere)."""
    for path in sorted((ROOT / "ltsgns_pyro").rglob("*.py")):
        if path.name == "seeding.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "derive_seed":
                pytest.fail(f"{path.relative_to(ROOT)}:{node.lineno} calls derive_seed; use seeding.stream_seed")
            if isinstance(node, ast.Assign):
                names = [t.id for t in node.targets if isinstance(t, ast.Name)]
                assert not any("STREAM" in n for n in names), f"{path.relative_to(ROOT)} defines a stream {names}"
