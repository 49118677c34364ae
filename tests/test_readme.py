"""The Python examples of README.md and docs/*.md run as written, in order, in one folder that starts empty.

README's blocks come first (its first block, the five steps, writes the data set ``d/`` the others read),
then each page of ``DOCS`` in that order. The first block runs in a module fixture, so any block can also be
run alone (``-k "docs/model.md"``). Where a block states values in its comments (shapes, printed values), a
check below verifies them; a block without a check only has to run.

Also: the README is short and names the CI command exactly, the docs' links and ``docs/spec.md §N``
references resolve, no page points outside the repository, and the architecture page lists every module.
"""

from __future__ import annotations

import contextlib
import io
import math
import re
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ["data.md", "simulator.md", "model.md", "inference.md", "training.md", "baselines.md"]
PAGES = [README, *(ROOT / "docs" / d for d in DOCS)]
BLOCKS: list[tuple[str, str]] = [
    (f"{page.relative_to(ROOT)}[{i}]", code)
    for page in PAGES
    for i, code in enumerate(re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S))
]


def run_block(index: int) -> dict:
    name, code = BLOCKS[index]
    ns: dict = {"__name__": "readme"}
    exec(compile(code, name, "exec"), ns)
    return ns


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """An empty folder in which the README's first block has run (once for the module)."""
    path = tmp_path_factory.mktemp("readme")
    assert not any(path.iterdir())
    buf = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(buf):
        mp.chdir(path)
        ns = run_block(0)
    return path, ns, buf.getvalue()


def check_five_steps(ns: dict, out: str, path: Path) -> None:
    assert sorted(ns["paths"]) == ["test", "train", "val"]
    assert all((path / "d" / f"plate_{s}.h5").is_file() for s in ("train", "val", "test"))
    assert ns["tr"].mesh_pos.shape == (51, 81, 2) and len(ns["f"]) == 2 and ns["tasks"].num_train_tasks == 60
    assert out.splitlines() == ["torch.Size([1, 8]) 3", "True True"]
    pred = ns["pred"]
    assert pred.draws.shape == (32, 1, 51, 81, 2) and pred.mean.shape == (1, 51, 81, 2)
    assert float(pred.std.max()) > 0 and (path / "runs/first/best.pt").is_file()


def check_data(ns: dict, out: str, path: Path) -> None:
    assert out.strip() == "(51, 81, 2) True 9"
    assert abs(ns["raw"].mesh_pos[0, :, 1].min() + 1.0) < 1e-9  # world units: the fixed bottom row at y = -1


def check_lazy(ns: dict, out: str, path: Path) -> None:
    assert ns["lazy"].cache_info()["peak_bytes"] <= 64 * 2**20 and ns["batch"].num_tasks >= 1


def check_scene(ns: dict, out: str, path: Path) -> None:
    assert ns["tr"].mesh_pos.shape == (51, 81, 2) and ns["tr"].collider_pos.shape == (51, 57, 2)
    assert "disk_contact" in out and ns["result"].positions.shape == (6, 81, 2)


def check_families(ns: dict, out: str, path: Path) -> None:
    assert out.splitlines() == ["['plate', 'tissue'] gripper_pos 600", "0.2 0.01"]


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


def check_training(ns: dict, out: str, path: Path) -> None:
    steps, mse, still = out.strip().splitlines()[-1].split()
    assert int(steps) == 2 and math.isfinite(float(mse)) and float(still) > 0
    assert (path / "runs/readme/last.pt").is_file() and (path / "runs/readme/eval/eval.csv").is_file()


def check_shipped(ns: dict, out: str, path: Path) -> None:
    assert out.strip() == "plate [48, 4, 16] 0" and not any(p.requires_grad for p in ns["model"].parameters())


def check_baseline_training(ns: dict, out: str, path: Path) -> None:
    assert ns["pred"].shape == (1, 51, 81, 2) and (path / "runs/mgn_tiny/checkpoint.pt").is_file()
    assert all(math.isfinite(v) for v in eval(out.strip().splitlines()[-1]).values())  # noqa: S307


def check_mgn_step(ns: dict, out: str, path: Path) -> None:
    assert ns["next_pos"].shape == (1, 81, 2) and ns["positions"].shape == (1, 6, 81, 2)


#: a phrase that identifies a block, and the check of what its comments state (each phrase in exactly one block)
CHECKS: list[tuple[str, Callable[[dict, str, Path], None]]] = [
    ("lg.infer_latent(", check_five_steps),
    ('normalized=False)', check_data),
    ("LazyTaskSet(", check_lazy),
    ("build_plate_scene", check_scene),
    ('family("tissue").kinematic_name', check_families),
    ("Predictive(model, guide=guide, num_samples=3)", check_model),
    ("rk4_prodmp(p,", check_prodmp),
    ("effective_linear_backend()", check_kernels),
    ("def half_space", check_half_space),
    ("def model(x, y)", check_regression),
    ("from inference import compare", check_compare),
    ("runs/readme", check_training),
    ('lg.pretrained("plate")\nmodel', check_shipped),
    ("train_baseline(", check_baseline_training),
    ("MeshStepModel.for_task", check_mgn_step),
]


def check_of(index: int) -> Callable[[dict, str, Path], None] | None:
    code = BLOCKS[index][1]
    found = [check for phrase, check in CHECKS if phrase in code]
    return found[0] if found else None


def test_every_check_matches_exactly_one_block():
    assert "lg.generate_dataset(" in BLOCKS[0][1], "README's first Python block must write the data set d/"
    for phrase, check in CHECKS:
        hits = [name for name, code in BLOCKS if phrase in code]
        assert len(hits) == 1, f"{check.__name__}: phrase {phrase!r} is in blocks {hits} (expected one)"


@pytest.mark.parametrize("index", range(len(BLOCKS)), ids=[name for name, _ in BLOCKS])
def test_block_runs_in_order(index, folder, monkeypatch, capsys):
    path, first, first_out = folder
    monkeypatch.chdir(path)
    if index == 0:
        ns, out = first, first_out
    else:
        ns = run_block(index)
        out = capsys.readouterr().out
    check = check_of(index)
    if check is not None:
        check(ns, out, path)


def test_readme_is_short_and_has_the_ci_command():
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert ci in text, "the README's test command must be exactly what .ci/run runs"


def _markdown_files() -> list[Path]:
    return [README, ROOT / "CHANGELOG.md", ROOT / "benchmarks" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


#: pages other engineers write on their own branches; linked from the docs map before they land
PENDING_PAGES = {"docs/interop.md", "docs/tasks.md"}


def test_links_resolve_inside_the_repository():
    for page in _markdown_files():
        text = page.read_text()
        assert "shared/SPEC" not in text and "SPEC" + " §" not in text, f"{page.name} points outside the repository"
        assert not re.search(r"\bissue \d+", text), f"{page.relative_to(ROOT)} cites an issue number"
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
            if "://" in target:
                continue
            resolved = (page.parent / target).resolve()
            rel = str(resolved.relative_to(ROOT)) if resolved.is_relative_to(ROOT) else str(resolved)
            assert resolved.exists() or rel in PENDING_PAGES, f"{page.relative_to(ROOT)} links to missing {target}"


def test_spec_references_name_existing_sections():
    sections = set(re.findall(r"^## §(\d+)", (ROOT / "docs" / "spec.md").read_text(), flags=re.M))
    assert sections == {str(i) for i in range(9)}
    files = [*ROOT.glob("ltsgns_pyro/**/*.py"), *ROOT.glob("inference/**/*.py"), *ROOT.glob("tests/**/*.py"),
             *ROOT.glob("benchmarks/*.py"), *_markdown_files()]
    for f in files:
        for ref in re.findall(r"docs/spec\.md §(\d+)(?:[–-](\d+))?", f.read_text()):
            for n in filter(None, ref):
                assert n in sections, f"{f.relative_to(ROOT)} cites docs/spec.md §{n}, which does not exist"


def test_the_layout_block_names_every_module():
    """docs/architecture.md "Layout": every module of ltsgns_pyro/ and inference/ is listed."""
    layout = (ROOT / "docs" / "architecture.md").read_text().split("## Layout", 1)[1].split("```", 2)[1]
    for package in ("ltsgns_pyro", "inference"):
        for path in sorted((ROOT / package).rglob("*.py")):
            if path.name == "__init__.py" and path.parent.name != "ltsgns_pyro":
                assert f"{path.parent.relative_to(ROOT)}/" in layout or path.parent.name + "/" in layout, path
                continue
            rel = str(path.relative_to(ROOT))
            assert rel in layout or re.search(rf"(^|[\s,]){re.escape(path.name)}([\s,]|$)", layout, re.M), (
                f"docs/architecture.md Layout does not list {rel}"
            )
