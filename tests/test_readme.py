"""The README's Python examples run as written, in order, in one folder that starts empty (a fresh checkout).

One test per README block, in README order, over one module-scoped folder. The first block (data generation,
which later blocks read) runs in the fixture, so any block can also be run alone (``-k block3``). Where a
block states values in its comments (shapes, printed numbers), the test checks them.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
GENERATION = 0  # the block that writes d/plate_{train,val,test}.h5


def run_block(index: int) -> dict:
    ns: dict = {"__name__": "readme"}
    exec(compile(BLOCKS[index], f"README.md[python block {index}]", "exec"), ns)
    return ns


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """An empty folder in which the generation block has run (once for the module)."""
    path = tmp_path_factory.mktemp("readme")
    assert not any(path.iterdir())
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(path)
        ns = run_block(GENERATION)
    return path, ns


def check_generation(ns: dict, out: str, path: Path) -> None:
    assert sorted(ns["paths"]) == ["test", "train", "val"]
    assert all((path / "d" / f"plate_{s}.h5").is_file() for s in ("train", "val", "test"))
    assert ns["tr"].mesh_pos.shape == (51, 81, 2) and len(ns["f"]) == 2


def check_families(ns: dict, out: str, path: Path) -> None:
    assert out.splitlines() == ["['plate', 'tissue'] gripper_pos 600", "0.2 0.01"]


def check_scene(ns: dict, out: str, path: Path) -> None:
    assert ns["tr"].mesh_pos.shape == (51, 81, 2) and ns["tr"].collider_pos.shape == (51, 57, 2)
    assert "disk_contact" in out and ns["result"].positions.shape == (6, 81, 2)


def check_model(ns: dict, out: str, path: Path) -> None:
    assert ns["trace"].nodes["z"]["value"].shape == (2, 8) and ns["log_p"].shape == (4, 2)
    assert ns["pred"].shape == (2, 51, 81, 2) and (path / "prediction.png").is_file()
    assert ns["out"]["trajectory"].shape == (3, 2, 51, 81, 2) and ns["out"]["context"].shape == (3, 2, 5, 81, 2)
    assert ns["tb"].id_space == "train" and torch.isfinite(ns["loss"])


def check_prodmp(ns: dict, out: str, path: Path) -> None:
    assert abs(float(out.split("tensor(")[1].split(",")[0]) - 1.3e-6) < 0.05e-6  # the comment's value
    assert torch.allclose(ns["p"].phi_grid.amax(0), torch.ones(10, dtype=torch.float64))


def check_kernels(ns: dict, out: str, path: Path) -> None:
    from ltsgns_pyro.nn import dense, fused

    first, diff = out.strip().splitlines()
    assert first == f"{dense.effective_linear_backend()} {fused.effective_fused_backend()}"
    assert 0 <= float(diff) < 1e-4 and ns["h"].shape == (50, 128)
    assert dense.linear_backend() == "auto" and fused.fused_backend() == "auto"  # switched back


def check_half_space(ns: dict, out: str, path: Path) -> None:
    assert (ns["guide"].moments()[0][:, 0] > 0).all()


def check_regression(ns: dict, out: str, path: Path) -> None:
    z = ns["z"]
    assert z.shape == (1000, 100, 2)
    torch.testing.assert_close(z.mean((0, 1)), torch.tensor([0.5, -0.2]), atol=0.05, rtol=0)


def check_compare(ns: dict, out: str, path: Path) -> None:
    rows = ns["rows"]
    assert len(rows) == 8 and not any(r["error"] for r in rows)
    assert (path / "runs/compare_example/compare.csv").is_file()
    semtrux = {r["budget"]: r["mean_err"] for r in rows if r["method"] == "SEMTRUX"}
    assert semtrux[30] < semtrux[10]


def check_baseline_training(ns: dict, out: str, path: Path) -> None:
    assert ns["pred"].shape == (1, 51, 81, 2) and (path / "runs/mgn_tiny/checkpoint.pt").is_file()
    assert all(math.isfinite(v) for v in eval(out.strip().splitlines()[-1]).values())  # noqa: S307


def check_mgn_step(ns: dict, out: str, path: Path) -> None:
    assert ns["next_pos"].shape == (1, 81, 2) and ns["positions"].shape == (1, 6, 81, 2)


def check_lazy(ns: dict, out: str, path: Path) -> None:
    assert ns["lazy"].cache_info()["peak_bytes"] <= 64 * 2**20 and ns["batch"].num_tasks >= 1


def check_training(ns: dict, out: str, path: Path) -> None:
    steps, mse, still = out.strip().splitlines()[-1].split()
    assert int(steps) == 2 and math.isfinite(float(mse)) and float(still) > 0
    assert (path / "runs/readme/last.pt").is_file() and (path / "runs/readme/eval/eval.csv").is_file()


#: per block, a phrase that identifies it and the check of what its comments state
CHECKS: list[tuple[str, Callable[[dict, str, Path], None]]] = [
    ("generate_dataset(", check_generation),
    ("family(\"tissue\").kinematic_name", check_families),
    ("build_plate_scene", check_scene),
    ("Predictive(model, guide=guide, num_samples=3)", check_model),
    ("rk4_prodmp(p,", check_prodmp),
    ("effective_linear_backend()", check_kernels),
    ("def half_space", check_half_space),
    ("def model(x, y)", check_regression),
    ("from inference import compare", check_compare),
    ("train_baseline(", check_baseline_training),
    ("MeshStepModel.for_task", check_mgn_step),
    ("LazyTaskSet(", check_lazy),
    ("evaluate_run(", check_training),
]


def test_every_block_has_its_check_in_readme_order():
    assert len(BLOCKS) == len(CHECKS), "a README python block was added or removed: add or remove its check here"
    for index, (phrase, _) in enumerate(CHECKS):
        assert phrase in BLOCKS[index], f"README python block {index} should contain {phrase!r}"


@pytest.mark.parametrize("index", range(len(BLOCKS)), ids=lambda i: f"block{i}")
def test_readme_block_runs_in_order(index, folder, monkeypatch, capsys):
    path, generated = folder
    monkeypatch.chdir(path)
    if index == GENERATION:
        ns, out = generated, ""
    else:
        ns = run_block(index)
        out = capsys.readouterr().out
    CHECKS[index][1](ns, out, path)


def test_readme_has_examples_and_the_ci_command():
    assert len(BLOCKS) >= 3
    ci = (README.parent / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert ci in README.read_text(), "the README's test command must be exactly what .ci/run runs"


def test_the_layout_block_names_every_module():
    """README "Layout": every module of ltsgns_pyro/ and inference/ is listed (by path or by name under its package)."""
    layout = README.read_text().split("## Layout", 1)[1].split("```", 2)[1]
    root = README.parent
    for package in ("ltsgns_pyro", "inference"):
        for path in sorted((root / package).rglob("*.py")):
            if path.name == "__init__.py":
                assert f"{path.parent.relative_to(root)}/" in layout or path.parent.name + "/" in layout, path
                continue
            rel = str(path.relative_to(root))
            assert rel in layout or re.search(rf"(^|[\s,]){re.escape(path.name)}([\s,]|$)", layout, re.M), (
                f"README Layout does not list {rel}"
            )


def test_benchmark_numbers_quoted_in_the_text_agree_with_the_table():
    """A benchmark's key=value stated in prose and in the Benchmarks table is one measurement."""
    text = README.read_text()
    for key in ("prodmp_max_err",):
        values = set(re.findall(rf"{key}=([0-9.e+-]+)", text))
        assert len(values) == 1, f"README quotes {key} as {sorted(values)}"
