"""Refinement study of the ground truth (docs/spec.md §1): time steps, contact, bending locking.

* **Plate**: seeds × ν ∈ {−0.9, 0, 0.49}, each simulated at the default sub-steps and at 2×, 4×, 16×
  that; every level's RMS position difference to the 16× run (relative to its largest displacement), its
  seconds per trajectory, and the deepest edge (segment) penetration into the disk over all runs.
* **Tissue**: seeds × ν at the default sub-steps, 2× and 4× (reference: 4×), same measures.
* **Cantilever**: tip deflection / beam theory for the old linear slab (P1, 2 node layers) and the P2
  tissue discretisation (1 and 2 elements through the thickness, and 4× refined along the length) on a thin
  5 mm strip (where locking is strongest), and the P2 discretisation at the flap's thickness
  (``tissue.THICKNESS``: the ``tissue_bending_ratio`` figures).

The accuracy-against-time curve is saved as ``--out/convergence.png`` (and ``.csv``). Timing is printed,
never asserted; the machine may be loaded. ``--quick`` (~1–2 min on a loaded 2-core machine): 2 plate
seeds, 1 tissue seed recording 25 frames. The last line is exactly
``plate_refine_err=X tissue_refine_err=Y tissue_bending_ratio_nu0=A tissue_bending_ratio_nu049=B
max_edge_penetration=P`` (X: worst default-vs-16× plate error, Y: worst default-vs-4× tissue error).

Usage: ``python benchmarks/bench_convergence.py [--quick] [--out runs/bench_convergence]``
"""

from __future__ import annotations

import argparse
import csv
import os
from pathlib import Path

import numpy as np

from ltsgns_pyro.data.generate import trajectory_seed
from ltsgns_pyro.scenes import generate_plate, generate_tissue
from ltsgns_pyro.scenes.cantilever import cantilever_ratio
from ltsgns_pyro.scenes.refinement import edge_penetration, relative_rms, timed
from ltsgns_pyro.scenes.tissue import THICKNESS

NUS = (-0.9, 0.0, 0.49)


def study(gen, seeds: list[int], factors: tuple[int, ...], num_steps: int | None,
          penetration: bool) -> tuple[list[dict], float]:
    """Rows ``{level, substeps, err_mean, err_max, s_per_traj}`` against the finest level, and max penetration."""
    errs = {f: [] for f in factors}
    secs = {f: [] for f in factors}
    subs = {}
    pen = 0.0
    kw = {} if num_steps is None else {"num_steps": num_steps}
    for seed in seeds:
        for nu in NUS:
            base = None
            runs = {}
            for f in factors:
                n = None if base is None else base * f
                tr, t = timed(lambda s, nu, substeps: gen(s, nu=nu, substeps=substeps, **kw), seed, nu, n)
                base = base or tr.params["substeps"]
                subs[f] = base * f
                runs[f], _ = tr, secs[f].append(t)
                if penetration:
                    pen = max(pen, edge_penetration(tr))
            ref = runs[factors[-1]]
            for f in factors:
                errs[f].append(relative_rms(runs[f], ref))
            print(f"  seed {seed:>10} nu {nu:+.2f}: " + "  ".join(f"x{f}: {errs[f][-1]:.4f}" for f in factors[:-1]),
                  flush=True)
    rows = [{"level": f"x{f}", "substeps": subs[f], "err_mean": float(np.mean(errs[f])),
             "err_max": float(np.max(errs[f])), "s_per_traj": float(np.mean(secs[f]))} for f in factors]
    return rows, pen


def print_table(task: str, rows: list[dict]) -> None:
    ref = rows[-1]["level"]
    print(f"{task}: RMS difference to the {ref} run (relative to the largest displacement)")
    print(f"{'level':<7}{'substeps':>9}{'mean err':>10}{'max err':>10}{'s/traj':>9}{'time ratio':>11}")
    for r in rows:
        print(f"{r['level']:<7}{r['substeps']:>9}{r['err_mean']:>10.4f}{r['err_max']:>10.4f}{r['s_per_traj']:>9.2f}"
              f"{r['s_per_traj'] / rows[0]['s_per_traj']:>11.2f}")


def plot(curves: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(curves), figsize=(5 * len(curves), 4))
    for ax, (task, rows) in zip(np.atleast_1d(axes), curves.items(), strict=True):
        rows = rows[:-1]  # the reference has zero error
        ax.loglog([r["s_per_traj"] for r in rows], [max(r["err_max"], 1e-6) for r in rows], "o-", label="max")
        ax.loglog([r["s_per_traj"] for r in rows], [max(r["err_mean"], 1e-6) for r in rows], "s--", label="mean")
        for r in rows:
            ax.annotate(f"{r['substeps']} sub-steps", (r["s_per_traj"], max(r["err_max"], 1e-6)), fontsize=8)
        ax.axhline(0.01, color="k", lw=0.8, ls=":")
        ax.set_xlabel("seconds per trajectory")
        ax.set_ylabel("RMS error / largest displacement")
        ax.set_title(f"{task}: ground-truth accuracy vs time")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 plate seeds, 1 short tissue run")
    ap.add_argument("--out", default="runs/bench_convergence")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n_plate, n_tissue, tissue_steps = (2, 1, 25) if args.quick else (9, 3, None)
    plate_seeds = [trajectory_seed(0, "train", i) for i in range(n_plate)]
    tissue_seeds = [trajectory_seed(0, "train", i) for i in range(n_tissue)]

    print(f"load average at start (1/5/15 min): {os.getloadavg()} on {os.cpu_count()} cores")
    print("plate refinement study")
    plate_rows, pen = study(generate_plate, plate_seeds, (1, 2, 4, 16), None, penetration=True)
    print("tissue refinement study" + (f" ({tissue_steps} frames)" if tissue_steps else ""))
    tissue_factors = (1, 4) if args.quick else (1, 2, 4)
    tissue_rows, _ = study(generate_tissue, tissue_seeds, tissue_factors, tissue_steps, penetration=False)
    print_table("plate", plate_rows)
    print_table("tissue", tissue_rows)
    print(f"max edge penetration into the disk (all plate runs): {pen:.2e}")

    print("cantilever tip deflection / beam theory (1 = exact; < 1 = locking)")
    meshes = [("P1 slab, 2 node layers", {"element": "p1"}), ("P2, 1 element thick", {"cells_thick": 1}),
              ("P2, 2 elements thick", {}), ("P2, 2 thick, 4x along", {"refine": 4}),
              (f"P2, 2 thick, {THICKNESS * 1e3:g} mm (tissue)", {"thickness": THICKNESS})]
    print(f"{'mesh':<32}" + "".join(f"{'nu=' + str(nu):>10}" for nu in (0.0, 0.3, 0.49)))
    ratios = {}
    for name, kw in meshes:
        r = [cantilever_ratio(nu, **kw) for nu in (0.0, 0.3, 0.49)]
        ratios[name] = r
        print(f"{name:<32}" + "".join(f"{v:>10.3f}" for v in r))
    tissue_r = ratios[meshes[-1][0]]

    with open(out / "convergence.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["task", "level", "substeps", "err_mean", "err_max", "s_per_traj"])
        w.writeheader()
        for task, rows in (("plate", plate_rows), ("tissue", tissue_rows)):
            for r in rows:
                w.writerow({"task": task, **r})
    plot({"plate": plate_rows, "tissue": tissue_rows}, out / "convergence.png")
    print(f"wrote {out / 'convergence.png'} and {out / 'convergence.csv'}; load average {os.getloadavg()}")
    print(f"plate_refine_err={plate_rows[0]['err_max']:.4f} tissue_refine_err={tissue_rows[0]['err_max']:.4f} "
          f"tissue_bending_ratio_nu0={tissue_r[0]:.3f} tissue_bending_ratio_nu049={tissue_r[2]:.3f} "
          f"max_edge_penetration={pen:.2e}")


if __name__ == "__main__":
    main()
