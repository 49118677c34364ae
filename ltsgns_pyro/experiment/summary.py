"""``summary.md`` and figures of an experiment (docs/spec.md §8; the paper's Figures 3–4).

Statistics are mean ± std (sample std, ``ddof = 1``; 0 for one seed) over seeds of the per-run means over test
trajectories. Each of the paper's four claims is stated as holds / does not hold with the measured ratio beside
the paper's (:mod:`ltsgns_pyro.experiment.reference`); a claim lacking the runs it needs is "not measured".
"""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import numpy as np

from ltsgns_pyro.experiment.reference import PAPER
from ltsgns_pyro.experiment.results import read_results, write_text_atomic

Key = tuple[str, str, int, str]  # method, context type, C, metric
BASELINE_NAMES = {"mgn": "MGN", "mgn-m": "MGN(M)", "mgn-mp": "MGN(MP)"}


def aggregate(path: str | os.PathLike) -> dict[Key, tuple[float, float, int]]:
    """``(method, context_type, C, metric) -> (mean, std, n_seeds)`` over seeds."""
    vals: dict[Key, list[float]] = defaultdict(list)
    for r in read_results(path):
        vals[(r["method"], r["context_type"], int(r["C"]), r["metric"])].append(float(r["value"]))
    out = {}
    for k, v in vals.items():
        a = np.asarray(v)
        out[k] = (float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0, len(a))
    return out


def _mean(stats: dict, key: Key) -> float | None:
    s = stats.get(key)
    return s[0] if s else None


def _paper(task: str, key: Key) -> float | None:
    return PAPER.get((task, *key))


def _ratio(a: float | None, b: float | None) -> str:
    return f"{a / b:.3g}" if a is not None and b is not None and b > 0 else "n/a"


def claims(stats: dict, task: str, metric: str = "rollout_mse") -> list[tuple[str, str, str, str]]:
    """The four claims of docs/spec.md §8: ``(claim, verdict, measured ratio, paper ratio)``; ratio > 1 favours
    the claim."""
    mesh = sorted(c for (m, t, c, k) in stats if m == "ltsgns" and t == "mesh" and k == metric)
    pc = sorted(c for (m, t, c, k) in stats if m == "ltsgns" and t == "pointcloud" and k == metric)
    lts = {c: _mean(stats, ("ltsgns", "mesh", c, metric)) for c in mesh}
    ltsp = {c: _mean(stats, ("ltsgns", "pointcloud", c, metric)) for c in pc}
    mgn = _mean(stats, ("mgn", "none", 0, metric))
    mgnm = _mean(stats, ("mgn-m", "none", 0, metric))
    p_lts = {c: _paper(task, ("ltsgns", "mesh", c, metric)) for c in (1, 10, 30)}
    p_mgn, p_mgnm = _paper(task, ("mgn", "none", 0, metric)), _paper(task, ("mgn-m", "none", 0, metric))
    out = []

    def verdict(measured: bool | None) -> str:
        return "not measured" if measured is None else ("holds" if measured else "does not hold")

    c1 = lts.get(1)
    out.append(("1. LTS-GNS (mesh, C = 1) beats MGN [MGN / LTS-GNS(C=1)]",
                verdict(None if c1 is None or mgn is None else c1 < mgn), _ratio(mgn, c1), _ratio(p_mgn, p_lts[1])))
    if len(mesh) >= 2:
        seq = [lts[c] for c in mesh]
        mono = all(b <= a for a, b in zip(seq, seq[1:], strict=False))
        ok = seq[-1] < seq[0]
        note = "" if mono else " (not monotone in C)"
        cmax = mesh[-1]
        p_hi = _paper(task, ("ltsgns", "mesh", cmax, metric))
        out.append((f"2. LTS-GNS improves with C [LTS-GNS(C={mesh[0]}) / LTS-GNS(C={cmax})]", verdict(ok) + note,
                    _ratio(seq[0], seq[-1]), _ratio(_paper(task, ("ltsgns", "mesh", mesh[0], metric)), p_hi)))
    else:
        out.append(("2. LTS-GNS improves with C", "not measured", "n/a", "n/a"))
    c10 = lts.get(10)
    scope = "" if task == "plate" else " (the paper states this for the plate)"
    out.append((f"3. LTS-GNS (mesh, C = 10) beats MGN(M){scope} [MGN(M) / LTS-GNS(C=10)]",
                verdict(None if c10 is None or mgnm is None else c10 < mgnm), _ratio(mgnm, c10),
                _ratio(p_mgnm, p_lts[10])))
    common = [c for c in pc if c in lts]
    if common and mgn is not None:
        worse = all(ltsp[c] > lts[c] for c in common)
        beats = all(ltsp[c] < mgn for c in common)
        c = 10 if 10 in common else common[-1]
        pp = _paper(task, ("ltsgns", "pointcloud", c, metric))
        pm = _paper(task, ("ltsgns", "mesh", c, metric))
        claim4 = f"4. point-cloud context is worse than mesh but beats MGN, all C [PC/mesh; MGN/PC at C={c}]"
        out.append((claim4,
                    verdict(worse and beats) + ("" if worse and beats else
                                                f" (worse than mesh: {worse}; beats MGN: {beats})"),
                    f"{_ratio(ltsp[c], lts[c])}; {_ratio(mgn, ltsp[c])}", f"{_ratio(pp, pm)}; {_ratio(p_mgn, pp)}"))
    else:
        out.append(("4. point-cloud context is worse than mesh but beats MGN", "not measured", "n/a", "n/a"))
    return out


def _fmt(s: tuple[float, float, int] | None) -> str:
    return "—" if s is None else f"{s[0]:.3e} ± {s[1]:.1e} (n={s[2]})"


def write_figures(stats: dict, out: Path) -> list[Path]:
    """``figures/{metric}_vs_C.png``: LTS-GNS mesh / point cloud vs C (mean ± std), baselines as bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for metric, title in (("rollout_mse", "Rollout MSE"), ("last_step_mse", "Last-step MSE")):
        fig, ax = plt.subplots(figsize=(5.5, 4))
        colors = iter(plt.rcParams["axes.prop_cycle"].by_key()["color"])
        for ctx, label in (("mesh", "LTS-GNS (mesh)"), ("pointcloud", "LTS-GNS (point cloud)")):
            cs = sorted(c for (m, t, c, k) in stats if m == "ltsgns" and t == ctx and k == metric)
            if not cs:
                continue
            mu = np.array([stats[("ltsgns", ctx, c, metric)][0] for c in cs])
            sd = np.array([stats[("ltsgns", ctx, c, metric)][1] for c in cs])
            col = next(colors)
            ax.plot(cs, mu, "o-", color=col, label=label)
            ax.fill_between(cs, np.maximum(mu - sd, mu * 1e-3), mu + sd, color=col, alpha=0.2)
        for m, name in BASELINE_NAMES.items():
            s = stats.get((m, "none", 0, metric))
            if s is None:
                continue
            col = next(colors)
            ax.axhline(s[0], color=col, ls="--", label=name)
            ax.axhspan(max(s[0] - s[1], s[0] * 1e-3), s[0] + s[1], color=col, alpha=0.15)
        ax.set_yscale("log")
        ax.set_xlabel("context size C")
        ax.set_ylabel(title)
        ax.legend(fontsize=8)
        ax.set_title(f"{title} vs C (mean ± std over seeds)")
        fig.tight_layout()
        p = fig_dir / f"{metric}_vs_C.png"
        tmp = p.with_name(p.stem + ".tmp.png")
        fig.savefig(tmp, dpi=110)
        plt.close(fig)
        os.replace(tmp, p)
        paths.append(p)
    return paths


def write_summary(results: str | os.PathLike, out_dir: str | os.PathLike, task: str, split: str = "test",
                  frames: bool = True, data_dir: str | os.PathLike | None = None) -> Path:
    """Write ``OUT/summary.md`` (tables, claims) and the figures from ``results``; with ``frames`` also the
    last-step frames of the finished runs (:mod:`ltsgns_pyro.experiment.frames`; data in ``data_dir``, default
    ``OUT/data``); returns the summary path."""
    out = Path(out_dir)
    stats = aggregate(results)
    figs = write_figures(stats, out)
    if frames:
        from ltsgns_pyro.experiment.frames import write_last_step_frames

        try:
            path = write_last_step_frames(out, split=split, data_dir=data_dir)
        except (OSError, ValueError, KeyError, RuntimeError) as e:  # the tables must not depend on the pictures
            print(f"write_summary: last-step frames skipped ({type(e).__name__}: {e})")
            path = None
        figs = [*figs, *([path] if path is not None else [])]
    lines = [f"# Experiment summary ({task})", "",
             "Mesh-node MSE in normalised coordinates, frames 1..T (t = 0 excluded); mean ± std over seeds (n). "
             "Paper values (docs/spec.md §8) are on SOFA data: compare orderings and ratios, not absolute values.", ""]
    for metric in ("rollout_mse", "last_step_mse"):
        lines += [f"## {metric}", "", "| method | context | C | measured | paper |", "|---|---|---|---|---|"]
        for key in sorted(k for k in stats if k[3] == metric):
            m, t, c, _ = key
            p = _paper(task, key)
            lines.append(f"| {m} | {t} | {c if c else '—'} | {_fmt(stats[key])} | {'—' if p is None else f'{p:.2e}'} |")
        lines.append("")
    lines += ["## The paper's claims (rollout MSE)", "", "| claim [ratio] | verdict | measured ratio | paper ratio |",
              "|---|---|---|---|"]
    for claim, v, r, p in claims(stats, task):
        lines.append(f"| {claim} | {v} | {r} | {p} |")
    train = [(k, s) for k, s in stats.items() if k[3] == "train_s"]
    if train:
        lines += ["", "## Training per run: optimiser-step wall and CPU time (s), steps", ""]
        for (m, t, c, _), s in sorted(train):
            n, cpu = stats.get((m, t, c, "train_steps")), stats.get((m, t, c, "train_cpu_s"))
            steps = f", {n[0]:.0f} ± {n[1]:.0f} steps" if n else ""
            cpu_s = f", CPU {cpu[0]:.1f} ± {cpu[1]:.1f} s" if cpu else ""
            lines.append(f"* {m} {t}: wall {s[0]:.1f} ± {s[1]:.1f} s{cpu_s}{steps} (n={s[2]})")
    lines += ["", "Figures:", ""] + [f"* [{p.name}](figures/{p.name})" for p in figs]
    path = out / "summary.md"
    write_text_atomic(path, "\n".join(lines) + "\n")
    return path


__all__ = ["aggregate", "claims", "write_figures", "write_summary"]
