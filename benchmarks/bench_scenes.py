"""Benchmark the ground-truth scene generators (docs/spec.md §1).

Times one trajectory per seed for each task, a tissue trajectory with the current linear solver (matrix-free
P2 stiffness products, CHOLMOD's Cholesky factor as preconditioner, refactorisation by the drift rule with the
reused nested-dissection ordering, CG started from the Galerkin guess in the span of the last sub-steps'
solutions) against the same with generator version 5's SuperLU float32 preconditioner and against the
previous one (step matrix assembled every sub-step, refactorisation only when a solve needs more than
``REFACTOR_ITER`` iterations, SuperLU's ordering recomputed, the extrapolated initial guess) in the same
process, alternating, with the accuracy check (max position difference relative to the largest
displacement), and a plate scene with vs without its contact effect (the same scene minus ``disk_contact``,
same sub-steps). The tissue solvers share the element kernels of this version (the batched polar
decomposition, grouped ``K₀``), so the ratios are the linear solver's share only.

The tissue's cost depends on ν (seed 1, ν = 0, needs about half the CG iterations of ν = −0.9 or 0.49), so
the tissue seeds cover the three discrete ν: the data-set estimate uses their mean.
Timing is printed, never asserted. The last line is
exactly ``plate_s_per_traj=X tissue_s_per_traj=Y contact_share=Z`` with
``Z = (t_with − t_without) / t_without``.

Usage: ``python benchmarks/bench_scenes.py [--quick]`` (``--quick`` finishes within a minute).
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

import numpy as np

from ltsgns_pyro.families import family
from ltsgns_pyro.scenes import Simulator, build_plate_scene
from ltsgns_pyro.scenes.plate import PLATE_STEPS
from ltsgns_pyro.scenes.tissue import SETTLE_MAX_ITERATIONS, SETTLE_TOL, TISSUE_STEPS, build_tissue_scene
from ltsgns_pyro.scenes.tissue import _settled as tissue_settled

TISSUE_SEEDS_QUICK = (1, 2, 4)  # ν = 0, −0.9, 0.49


def time_generator(task: str, seeds) -> tuple[np.ndarray, np.ndarray]:
    """Wall and CPU seconds of the task's generator per seed, each from scratch (the tissue's settled-state
    cache emptied first: a data set reuses it for ~90 % of its trajectories, so this is the conservative cost)."""
    gen = family(task).generator
    wall, cpu = [], []
    for s in seeds:
        tissue_settled.clear()
        t0, c0 = time.perf_counter(), time.process_time()
        gen(s)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return np.array(wall), np.array(cpu)


def time_contact(seeds: range, repeats: int) -> tuple[float, float]:
    """Mean seconds per plate trajectory with and without the contact effect."""
    with_c, without_c = [], []
    for s in seeds:
        scene, _ = build_plate_scene(s)
        scene = replace(scene, substeps=Simulator(scene).substeps)
        bare = scene.without("disk_contact")
        for _ in range(repeats):
            for sc, acc in ((scene, with_c), (bare, without_c)):
                t0 = time.perf_counter()
                Simulator(sc).run(PLATE_STEPS)
                acc.append(time.perf_counter() - t0)
    return float(np.median(with_c)), float(np.median(without_c))


def time_tissue_solver(seed: int) -> dict[str, tuple[float, float, int, int, np.ndarray]]:
    """One tissue trajectory with the previous, the SuperLU-preconditioned (generator version 5's preconditioner:
    float32 LU, ``FACTOR_COST`` 25) and the current linear solver (CHOLMOD's Cholesky factor, ``cholesky.py``):
    ``{label: (seconds, CPU seconds, CG iterations, factorisations, positions)}``, same process, alternating
    (CPU seconds of this process are less affected than wall time by other jobs sharing the core)."""
    out = {}
    for label in ("previous solver", "SuperLU precond.", "current solver"):
        scene, _ = build_tissue_scene(seed)
        t0, c0 = time.perf_counter(), time.process_time()
        sim = Simulator(scene)
        new = label != "previous solver"
        sim.matrix_free = sim.solver.reuse_ordering = new
        if not new:
            sim.solver.factor_cost = None
            sim.galerkin_basis = 0
        if label == "SuperLU precond.":
            sim.solver.cholmod, sim.solver.factor_cost = False, 25
        sim.settle(SETTLE_MAX_ITERATIONS, tol=SETTLE_TOL)
        pos = sim.run(TISSUE_STEPS).positions
        out[label] = (time.perf_counter() - t0, time.process_time() - c0, sim.solver.cg_iterations,
                      sim.solver.factorizations, pos)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few seeds, finishes within ~60 s")
    args = ap.parse_args(argv)
    n_plate, repeats = (6, 2) if args.quick else (30, 3)
    tissue_seeds = TISSUE_SEEDS_QUICK if args.quick else range(1, 13)
    print(f"load average at start (1/5/15 min): {os.getloadavg()} on {os.cpu_count()} cores")
    family("plate").generator(0)  # warm-up (imports, caches)
    rows = []
    plate, plate_cpu = time_generator("plate", range(1, 1 + n_plate))
    rows.append(("plate", plate, plate_cpu))
    tissue, tissue_cpu = time_generator("tissue", tissue_seeds)
    rows.append(("tissue", tissue, tissue_cpu))
    policies = time_tissue_solver(4)
    (t_old, c_old, _, _, p_old), (t_lu, c_lu, _, _, p_lu), (t_new, c_new, _, _, p_new) = policies.values()
    scale = np.abs(p_old - p_old[0]).max()
    diff, diff_lu = np.abs(p_new - p_old).max() / scale, np.abs(p_new - p_lu).max() / scale
    for label, (t, c, it, nf, _) in policies.items():
        print(f"tissue seed 4 (nu=0.49), {label:<16}{t:8.3f} s ({c:7.3f} s CPU)  {it:5d} CG iterations  "
              f"{nf:3d} factorisations")
    print(f"tissue solver speed-up {t_old / t_new:.2f}x wall, {c_old / c_new:.2f}x CPU "
          f"(over the SuperLU preconditioner {t_lu / t_new:.2f}x wall, {c_lu / c_new:.2f}x CPU); "
          f"max |x_new - x_old| / max displacement = {diff:.2e} ({diff_lu:.2e} vs SuperLU)")
    t_with, t_without = time_contact(range(100, 100 + max(2, n_plate // 2)), repeats)
    share = (t_with - t_without) / t_without
    print(f"{'task':<8}{'n':>4}{'mean s':>10}{'min s':>10}{'max s':>10}{'CPU s':>10}{'dataset (2 workers)':>22}"
          f"{'from CPU s':>12}")
    sizes = {t: sum(family(t).default_splits) for t in ("plate", "tissue")}  # the paper's splits: 945, 840
    for task, t, c in rows:
        est, est_cpu = sizes[task] * t.mean() / 2 / 60, sizes[task] * c.mean() / 2 / 60
        print(f"{task:<8}{t.size:>4}{t.mean():>10.3f}{t.min():>10.3f}{t.max():>10.3f}{c.mean():>10.3f}"
              f"{est:>17.1f} min{est_cpu:>8.1f} min")
    print(f"plate with contact {t_with:.4f} s, without {t_without:.4f} s (median of runs)")
    print(f"load average at end (1/5/15 min): {os.getloadavg()}")
    print(f"plate_s_per_traj={plate.mean():.4f} tissue_s_per_traj={tissue.mean():.4f} contact_share={share:.4f}")


if __name__ == "__main__":
    main()
