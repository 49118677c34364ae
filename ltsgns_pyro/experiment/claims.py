"""Summary of a claims-protocol grid (docs/claims_protocol.md): ratios with bootstrap intervals, verdicts, figures.

Inputs are the finished cells (``OUT/cells/*.json``, :mod:`.protocol`): per test trajectory, the rollout MSE of
every method and of "nothing moves" at every C. Outputs: ``OUT/results.csv`` (one row per cell, method, context
type, C and metric; rebuilt from the cells), ``OUT/summary.md`` and ``OUT/figures/``.

**Ratios** are ratios of means, ``mean(A) / mean(B)`` over seeds and test trajectories, oriented so that a ratio
above 1 favours the claim. **Intervals** (95 %) come from a paired bootstrap over the crossed seeds × test
trajectories: each replicate resamples the seeds and, independently, one set of test trajectories used by every
resampled seed and by both A and B (the same seed's runs of both methods, the same trajectories). **Verdicts**
read the interval: *holds* (it lies above 1), *fails* (below 1), *unresolved* (it contains 1), or *untested* when
the claim's reference method does not beat "nothing moves" (its interval of reference / nothing moves does not
lie below 1), *not measured* without the runs.

**Reference rows**: nothing moves; the material-blind oracle (per test trajectory the mean of the same scene
simulated at every material, the best a predictor without ν can do in expectation, for discrete ν); MGN(M), the
material known.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ltsgns_pyro.experiment.config import ExperimentConfig
from ltsgns_pyro.experiment.reference import PAPER
from ltsgns_pyro.experiment.results import write_results, write_text_atomic

NAMES = {"ltsgns": "LTS-GNS", "mgn": "MGN", "mgn-m": "MGN(M)", "mgn-mp": "MGN(MP)", "nothing_moves": "nothing moves",
         "oracle": "material-blind oracle"}
BOOTSTRAP = 2000
#: Series ``(method, context type, C)``; baselines use C = 0 (they see no context)
Series = tuple[str, str, int]


def load_cells(out: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted((out / "cells").glob("*.json"))]


def per_trajectory(cells: list[dict[str, Any]], mark: str = "1",
                   metric: str = "rollout_mse") -> dict[Series, dict[int, dict[int, float]]]:
    """``(method, context type, C) -> seed -> test trajectory -> value`` from the main cells at budget ``mark``."""
    out: dict[Series, dict[int, dict[int, float]]] = {}
    for doc in cells:
        if doc["phase"] != "main" or mark not in doc.get("test", {}):
            continue
        for ctx, res in doc["test"][mark].items():
            if not isinstance(res, dict) or "per_trajectory" not in res:
                continue
            for key, vals in res["per_trajectory"].items():
                name, c = key.split("@C=")
                if metric not in vals:
                    continue
                if name == "nothing_moves":
                    s: Series = ("nothing_moves", ctx, int(c))
                elif name == "ltsgns":
                    s = ("ltsgns", ctx, int(c))
                else:
                    s = (name, "none", 0)
                out.setdefault(s, {})[doc["seed"]] = dict(zip(vals["traj"], vals[metric], strict=True))
    return out


def _crossed(a: dict[int, dict[int, float]], b: dict[int, dict[int, float]]) -> tuple[np.ndarray, np.ndarray]:
    """``[S, T]`` arrays of the seeds both have and the trajectories every one of those seeds has in both."""
    seeds = sorted(set(a) & set(b))
    trajs = sorted(set.intersection(*(set(a[s]) & set(b[s]) for s in seeds))) if seeds else []
    if not trajs:
        return np.zeros((0, 0)), np.zeros((0, 0))
    return (np.array([[a[s][t] for t in trajs] for s in seeds]), np.array([[b[s][t] for t in trajs] for s in seeds]))


def ratio_interval(num: dict[int, dict[int, float]], den: dict[int, dict[int, float]], seed: int = 0,
                   n_boot: int = BOOTSTRAP) -> tuple[float, float, float, int]:
    """``mean(num) / mean(den)`` with a paired bootstrap 95 % interval; also the number of seeds.

    Seeds and test trajectories are crossed (every seed's runs are scored on the same trajectories), so each
    replicate resamples the seeds and, independently, one set of trajectories shared by all resampled seeds and
    by numerator and denominator: the trajectory effect a seed shares with the others is not averaged away. With
    few seeds (5: 126 distinct seed resamples) a percentile interval still errs on the narrow side.

    Example::

        >>> a = {0: {0: 2.0, 1: 4.0}, 1: {0: 2.0, 1: 4.0}}
        >>> b = {0: {0: 1.0, 1: 2.0}, 1: {0: 1.0, 1: 2.0}}
        >>> r, lo, hi, n = ratio_interval(a, b)
        >>> (r, lo, hi, n)
        (2.0, 2.0, 2.0, 2)
    """
    x, y = _crossed(num, den)
    if x.size == 0:
        return float("nan"), float("nan"), float("nan"), 0
    r = float(x.mean() / y.mean())
    rng = np.random.default_rng(seed)
    n_s, n_t = x.shape
    si = rng.integers(n_s, size=(n_boot, n_s))
    ti = rng.integers(n_t, size=(n_boot, n_t))
    # sums over the resampled (seed, trajectory) grid: counts of each seed times the row sums at the drawn columns
    cs = np.stack([np.bincount(row, minlength=n_s) for row in si])  # [n_boot, S]
    ct = np.stack([np.bincount(row, minlength=n_t) for row in ti])  # [n_boot, T]
    num_b = np.einsum("bs,st,bt->b", cs, x, ct)
    den_b = np.einsum("bs,st,bt->b", cs, y, ct)
    boots = np.where(den_b > 0, num_b / np.where(den_b > 0, den_b, 1), np.nan)
    lo, hi = np.nanpercentile(boots, [2.5, 97.5])
    return r, float(lo), float(hi), n_s


def mean_interval(vals: dict[int, dict[int, float]], seed: int = 0, n_boot: int = BOOTSTRAP) -> tuple[float, ...]:
    """Mean over seeds and trajectories with the two-level bootstrap 95 % interval."""
    ones = {s: {t: 1.0 for t in v} for s, v in vals.items()}
    return ratio_interval(vals, ones, seed, n_boot)


def verdict(lo: float, hi: float, reference_beats_nothing: bool | None) -> str:
    if not np.isfinite(lo):
        return "not measured"
    if reference_beats_nothing is False:
        return "untested"
    return "holds" if lo > 1 else "fails" if hi < 1 else "unresolved"


def _beats_nothing(data: dict[Series, Any], s: Series) -> bool | None:
    nm = data.get(("nothing_moves", "mesh", 1)) if s[1] == "none" else data.get(("nothing_moves", s[1], s[2]))
    if s not in data or nm is None:
        return None
    _, _, hi, _ = ratio_interval(data[s], nm)
    return bool(hi < 1)


def claims_table(data: dict[Series, Any], task: str, contexts: tuple[int, ...]) -> list[dict[str, Any]]:
    """The paper's four claims: ratio (> 1 favours the claim), interval, verdict, the paper's ratio."""
    def paper(s: Series) -> float | None:
        return PAPER.get((task, s[0], s[1], s[2], "rollout_mse"))

    def row(name: str, num: Series, den: Series, reference: Series) -> dict[str, Any]:
        if num not in data or den not in data:
            return {"claim": name, "ratio": float("nan"), "lo": float("nan"), "hi": float("nan"), "seeds": 0,
                    "verdict": "not measured", "paper": None}
        r, lo, hi, n = ratio_interval(data[num], data[den])
        pn, pd = paper(num), paper(den)
        return {"claim": name, "ratio": r, "lo": lo, "hi": hi, "seeds": n,
                "verdict": verdict(lo, hi, _beats_nothing(data, reference)),
                "paper": pn / pd if pn and pd else None}

    cmin, cmax = min(contexts), max(contexts)
    c10 = 10 if 10 in contexts else cmax
    mgn, mgnm = ("mgn", "none", 0), ("mgn-m", "none", 0)
    rows = [
        row("1. LTS-GNS (mesh, C = 1) beats MGN [MGN / LTS-GNS]", mgn, ("ltsgns", "mesh", cmin), mgn),
        row(f"2. LTS-GNS improves with C [C = {cmin} / C = {cmax}]", ("ltsgns", "mesh", cmin),
            ("ltsgns", "mesh", cmax), ("ltsgns", "mesh", cmin)),
        row(f"3. LTS-GNS (mesh, C = {c10}) beats MGN(M) [MGN(M) / LTS-GNS]", mgnm, ("ltsgns", "mesh", c10), mgnm),
        row(f"4a. point cloud worse than mesh (C = {c10}) [PC / mesh]", ("ltsgns", "pointcloud", c10),
            ("ltsgns", "mesh", c10), ("ltsgns", "mesh", c10)),
        row(f"4b. point cloud beats MGN (C = {c10}) [MGN / PC]", mgn, ("ltsgns", "pointcloud", c10), mgn),
    ]
    return rows


def cells_to_rows(cells: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``results.csv`` rows: per cell the training figures and, per budget mark, method, context type and C, the
    mean test metrics (``rollout_mse``, ``last_step_mse``, ``coverage90``, ``coverage90_latent``)."""
    rows = []
    for doc in cells:
        if doc["phase"] != "main":
            continue
        base = {"run": doc["key"], "seed": doc["seed"]}
        for metric in ("train_cpu_s", "train_wall_s"):
            rows.append({**base, "method": doc["method"], "context_type": "none", "C": 0, "metric": metric,
                         "value": repr(float(doc[metric]))})
        for mark, res in doc["test"].items():
            suffix = "" if mark == "1" else f"@x{mark}"
            rows.append({**base, "method": doc["method"], "context_type": "none", "C": 0,
                         "metric": "selected_step" + suffix, "value": repr(float(res["selected_step"]))})
            for ctx in ("mesh", "pointcloud"):
                for r in res.get(ctx, {}).get("rows", []):
                    method = r["method"]
                    c = int(r["context_size"]) if method in ("ltsgns", "nothing_moves") else 0
                    for metric in ("rollout_mse", "last_step_mse", "coverage90", "coverage90_latent"):
                        v = r.get(metric)
                        if v is None or not np.isfinite(v):
                            continue
                        rows.append({**base, "method": method, "context_type": ctx if c else "none", "C": c,
                                     "metric": metric + suffix, "value": repr(float(v))})
    return rows


def _pyplot() -> Any:
    """matplotlib's pyplot on the file-only Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def figure_vs_context(data: dict[Series, Any], contexts: tuple[int, ...], task: str, out: Path) -> Path:
    """Rollout MSE against C (the paper's Figures 3-4) with 95 % intervals; baselines and references as bands."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.2))
    colors = iter(plt.rcParams["axes.prop_cycle"].by_key()["color"])
    for ctx, label in (("mesh", "LTS-GNS (mesh)"), ("pointcloud", "LTS-GNS (point cloud)")):
        cs = [c for c in contexts if ("ltsgns", ctx, c) in data]
        if not cs:
            continue
        stats = np.array([mean_interval(data[("ltsgns", ctx, c)], n_boot=500)[:3] for c in cs])
        col = next(colors)
        ax.plot(cs, stats[:, 0], "o-", color=col, label=label)
        ax.fill_between(cs, stats[:, 1], stats[:, 2], color=col, alpha=0.2)
    refs = [(m, ("none", 0)) for m in ("mgn", "mgn-m", "mgn-mp")] + [("nothing_moves", ("mesh", 1)),
                                                                      ("oracle", ("mesh", 0))]
    for m, (ctx, c) in refs:
        s = (m, ctx, c)
        if s not in data:
            continue
        mu, lo, hi, _ = mean_interval(data[s], n_boot=500)
        col = next(colors)
        ax.axhline(mu, color=col, ls="--" if m.startswith("mgn") else ":", label=NAMES[m])
        ax.axhspan(lo, hi, color=col, alpha=0.12)
    ax.set_yscale("log")
    ax.set_xlabel("context size C")
    ax.set_ylabel("test rollout MSE (normalised)")
    ax.set_title(f"{task}: rollout MSE vs C (mean, 95 % interval over seeds and trajectories)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, out / "figures" / "rollout_mse_vs_C.png")


def figure_learning_curves(cells: list[dict[str, Any]], seed: int, task: str, out: Path) -> Path | None:
    """Validation MSE against training CPU time, every method, one seed."""
    plt = _pyplot()
    mains = [d for d in cells if d["phase"] == "main" and d["seed"] == seed]
    if not mains:
        return None
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for d in sorted(mains, key=lambda d: d["method"]):
        v = d["validations"]
        ax.plot([x["cpu_s"] / 60 for x in v], [x["val_mse"] for x in v], "o-", ms=3,
                label=f"{NAMES.get(d['method'], d['method'])} (lr {d['hyper']['lr']:g})")
    ax.set_yscale("log")
    ax.set_xlabel("training CPU minutes")
    ax.set_ylabel("validation rollout MSE")
    ax.set_title(f"{task}: learning curves, seed {seed}", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, out / "figures" / "learning_curves.png")


def figure_budget(cells: list[dict[str, Any]], seed: int, task: str, c: int, out: Path) -> Path | None:
    """Test rollout MSE against the budget multiple (seed ``seed``): does the ordering survive more training?"""
    plt = _pyplot()
    docs = [d for d in cells if d["phase"] == "main" and d["seed"] == seed and len(d.get("test", {})) > 1]
    if not docs:
        return None
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for d in sorted(docs, key=lambda d: d["method"]):
        xs, ys = [], []
        for mark, res in sorted(d["test"].items(), key=lambda kv: float(kv[0])):
            want = "ltsgns" if d["method"] == "ltsgns" else d["method"]
            for r in res["mesh"]["rows"]:
                if r["method"] == want and (want != "ltsgns" or int(r["context_size"]) == c):
                    xs.append(float(mark))
                    ys.append(r["rollout_mse"])
        label = f"LTS-GNS (mesh, C = {c})" if d["method"] == "ltsgns" else NAMES.get(d["method"], d["method"])
        ax.plot(xs, ys, "o-", label=label)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("training budget (× the grid's)")
    ax.set_ylabel("test rollout MSE")
    ax.set_title(f"{task}: more training, seed {seed}", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, out / "figures" / "rollout_mse_vs_budget.png")


def _oracle(cfg: ExperimentConfig, data_dir: Path, trajs: list[int], log: Callable[[str], None]) -> dict[int, float]:
    """Per test trajectory, the rollout MSE (frames 1..T, normalised coordinates) of the material-blind oracle:
    the mean of the same scene simulated at every material (:func:`ltsgns_pyro.diagnostics.
    material_blind_prediction`)."""
    from ltsgns_pyro.data.hdf5 import TrajectoryFile
    from ltsgns_pyro.diagnostics import material_blind_prediction

    f = TrajectoryFile(Path(data_dir) / f"{cfg.task}_{cfg.split}.h5")
    out = {}
    for i in trajs:
        tr = f[i]
        pred = np.asarray(material_blind_prediction(tr, f.normalization), dtype=np.float64)
        truth = np.asarray(tr.mesh_pos, dtype=np.float64)
        out[i] = float(((pred[1:] - truth[1:]) ** 2).mean())
    log(f"material-blind oracle on {len(out)} test trajectories")
    return out


def write_claims_summary(cfg: ExperimentConfig, out_dir: str | os.PathLike, data_dir: str | os.PathLike,
                         log: Callable[[str], None] = print) -> Path:
    """``results.csv``, ``summary.md`` and the figures of a claims-protocol grid from its finished cells."""
    out = Path(out_dir)
    cells = load_cells(out)
    write_results(out / "results.csv", cells_to_rows(cells))
    data = per_trajectory(cells)
    nm = data.get(("nothing_moves", "mesh", min(cfg.contexts)))
    if nm:
        oracle = _oracle(cfg, Path(data_dir), sorted({t for v in nm.values() for t in v}), log)
        data[("oracle", "mesh", 0)] = {s: {t: oracle[t] for t in v} for s, v in nm.items()}
    p = cfg.protocol
    lines = [f"# Claims protocol: {cfg.task}", "",
             "Test rollout MSE (mesh nodes, normalised coordinates, frames 1..T) — mean over seeds and test "
             "trajectories with a paired two-level bootstrap 95 % interval. Ratios > 1 favour the claim. Paper "
             "ratios are on the paper's SOFA data: compare orderings and ratios, not absolute values.", ""]
    lines += ["## Claims", "", "| claim [ratio] | ratio | 95 % interval | seeds | verdict | paper |",
              "|---|---|---|---|---|---|"]
    for r in claims_table(data, cfg.task, cfg.contexts):
        paper = "—" if r["paper"] is None else f"{r['paper']:.3g}"
        lines.append(f"| {r['claim']} | {r['ratio']:.3g} | [{r['lo']:.3g}, {r['hi']:.3g}] | {r['seeds']} | "
                     f"{r['verdict']} | {paper} |")
    lines += ["", "## Rollout MSE", "", "| method | context | C | mean | 95 % interval | seeds | / nothing moves |",
              "|---|---|---|---|---|---|---|"]
    nm1 = data.get(("nothing_moves", "mesh", min(cfg.contexts)))
    for s in sorted(data, key=lambda s: (s[0] != "ltsgns", s[0], s[1], s[2])):
        if s[0] == "nothing_moves" and s[2] != min(cfg.contexts):
            continue
        mu, lo, hi, n = mean_interval(data[s], n_boot=500)
        rel = ratio_interval(data[s], nm1, n_boot=200)[0] if nm1 else float("nan")
        lines.append(f"| {NAMES.get(s[0], s[0])} | {s[1]} | {s[2] or '—'} | {mu:.3e} | [{lo:.3e}, {hi:.3e}] | {n} "
                     f"| {rel:.3g} |")
    lines += ["", f"## Tuning (seed {p.tune_seed}, {p.tune_fraction:.2g} of the budget; validation rollout MSE, best "
              "of the run)", "", "| method | lr | σ (MGN) | steps | best validation MSE |",
              "|---|---|---|---|---|"]
    for d in sorted((d for d in cells if d["phase"] == "tune"), key=lambda d: (d["method"], d["key"])):
        lines.append(f"| {NAMES.get(d['method'], d['method'])} | {d['hyper']['lr']:g} | "
                     f"{d['hyper'].get('noise', '—')} | {d['steps']} | {d['best_val']:.4g} |")
    lines += ["", "## Training (main runs; CPU minutes at the 1x budget, wall minutes of the whole run)", "",
              "| run | lr | σ | θ steps | selected step | CPU min | wall min |",
              "|---|---|---|---|---|---|---|"]
    for d in sorted((d for d in cells if d["phase"] == "main"), key=lambda d: (d["method"], d["seed"])):
        one = d["test"].get("1")
        sel = one["selected_step"] if one else "— (" + d.get("diverged", "no finite validation") + ")"
        cpu = one["train_cpu_s"] if one else d["train_cpu_s"]
        lines.append(f"| {d['key']} | {d['hyper']['lr']:g} | {d['hyper'].get('noise', '—')} | {d['steps']} | {sel} "
                     f"| {cpu / 60:.1f} | {d['train_wall_s'] / 60:.1f} |")
    figs = [figure_vs_context(data, cfg.contexts, cfg.task, out) if data else None,
            figure_learning_curves(cells, p.tune_seed, cfg.task, out),
            figure_budget(cells, p.tune_seed, cfg.task, 10 if 10 in cfg.contexts else max(cfg.contexts), out)]
    lines += ["", "Figures:", ""] + [f"* [{f.name}](figures/{f.name})" for f in figs if f is not None]
    path = out / "summary.md"
    write_text_atomic(path, "\n".join(lines) + "\n")
    return path


__all__ = ["claims_table", "load_cells", "mean_interval", "per_trajectory", "ratio_interval", "verdict",
           "write_claims_summary"]
