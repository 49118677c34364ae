"""What each task can teach: the floors of the plate and tissue prediction problems (``ltsgns_pyro.diagnostics``).

For ``N`` seeds (the first ``N`` test-split seeds of base seed 0; ``--quick``: 6, default 30) every scene is
simulated at the three discrete materials ν ∈ {−0.9, 0, 0.49} (paired E), and measured against
"nothing moves" (rollout MSE over frames 1..T, frame 0 held, pooled over trajectories as a ratio of sums):

* **material ambiguity floor**: the ν-averaged trajectory against each material's (the best a material-blind
  predictor can do in expectation for discrete ν), pooled and per material;
* **ProDMP projection floor**: the best per-node least-squares ProDMP fit (10 basis functions, best τ of 31 in
  [0.3, 3.3], relative goal, zero initial velocity);
* **perturbation sensitivity**: the largest change of each trajectory, relative to its largest displacement,
  when the rest nodes are perturbed by 1e-4 × the body size, and (tissue) when the linear solver's and the
  settle's tolerances are 10× tighter;
* **frame 0** (tissue): the settled gravity state's out-of-plane deflection from the rest shape and its z
  extent, as fractions of the flap height, and its change with the 10× tighter tolerances;
* **context value**: for each test context size C (the evaluation's random context frames of test trajectory i),
  how many trajectories show only their rest state in every context frame, and both floors over the frames
  after each context's first informative frame (from the trajectory's first moving frame on);
* the median largest displacement, and the tissue's CPU seconds per trajectory (``time.process_time``, one
  thread; settles that miss the cache counted apart) with the estimate for the 840-trajectory data set on 2
  workers (19 × 3 settles). Timing is printed, never asserted; the machine may be shared.

A draw the simulator rejects (an element inverts at any material or variant) is replaced by the next derived
seed, as in data generation, and counted. ``--shard I/N`` measures only test trajectories ``i ≡ I (mod N)`` and
writes their records to ``--out/shard_I.json``; ``--merge`` reports from all shard records in ``--out`` (the
same figures as one process: the pooled floors are sums of per-trajectory pairs).

Writes ``--out/bench_tasks.json``. The last line is exactly ``plate_ambiguity=A tissue_ambiguity=B
plate_prodmp_floor=C tissue_prodmp_floor=D tissue_frame0_z_frac=E tissue_perturb_max=F`` (E: the largest
frame-0 deflection over seeds × materials; F: the largest of both tissue sensitivities).

Usage: ``python benchmarks/bench_tasks.py [--quick] [--out runs/bench_tasks]``, or on two cores
``python benchmarks/bench_tasks.py --shard 0/2 & python benchmarks/bench_tasks.py --shard 1/2; wait;
python benchmarks/bench_tasks.py --merge``
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

import ltsgns_pyro.scenes.tissue as tissue  # noqa: E402
from ltsgns_pyro import diagnostics as diag  # noqa: E402
from ltsgns_pyro.data.generate import MAX_ATTEMPTS, trajectory_seed  # noqa: E402
from ltsgns_pyro.families import family  # noqa: E402
from ltsgns_pyro.scenes import SimulationError  # noqa: E402
from ltsgns_pyro.tasks import TEST_CONTEXT_SIZES  # noqa: E402

TASKS = ("plate", "tissue")


class SettleClock:
    """CPU seconds of the tissue settles that miss the cache (wraps ``tissue.settled_simulator``)."""

    def __init__(self) -> None:
        self.seconds, self.count, self._real = 0.0, 0, tissue.settled_simulator

    def __call__(self, scene, column, *args, **kwargs):
        before = {id(x) for x in tissue._settled.values()}
        t0 = time.process_time()
        sim = self._real(scene, column, *args, **kwargs)
        if id(next(reversed(tissue._settled.values()))) not in before:  # a new entry: this call settled
            self.seconds += time.process_time() - t0
            self.count += 1
        return sim


def group_record(task: str, index: int, seed: int, clock: SettleClock) -> dict:
    """Every per-trajectory figure of the module docstring for the scene of ``seed`` (test trajectory ``index``)
    at the family's discrete materials; the pooled floors are sums of its ``(mse, mse_nothing_moves)`` pairs."""
    group, rows = [], []
    for nu in family(task).nu_discrete:
        settle0 = clock.seconds
        t0 = time.process_time()
        tr = diag.simulate_cached(task, seed, nu)
        row = {"nu": nu, "cpu_s": time.process_time() - t0 - (clock.seconds - settle0),
               "largest_displacement": diag.largest_displacement(tr),
               "first_moving_frame": diag.first_moving_frame(tr), **diag.perturbation_sensitivity(tr)}
        if task == "tissue":
            tight = diag.resimulate(tr, **diag.tight_tolerances(task))
            row |= {"frame0_deflection": tissue.tissue_frame0_deflection(tr),
                    "frame0_z_extent": float(np.ptp(tr.mesh_pos[0, :, 2]) / tissue.HEIGHT),
                    "frame0_tol_change": float(np.abs(tight.mesh_pos[0] - tr.mesh_pos[0]).max()
                                               / diag.largest_displacement(tr)),
                    "largest_out_of_plane": float(np.abs(tr.mesh_pos[:, :, 2] - tr.mesh_pos[:1, :, 2]).max()),
                    "direction": tr.params["direction"], "gripper_column": tr.params["gripper_column"]}
        group.append(tr)
        rows.append(row)
    projections = [diag.prodmp_projection(tr.mesh_pos) for tr in group]
    for row, tr, proj, amb, anch in zip(rows, group, projections, diag.ambiguity_errors(group),
                                        diag.ambiguity_errors(group, anchored=True), strict=True):
        row |= {"ambiguity": amb, "ambiguity_anchored": anch, "prodmp": diag.rollout_errors(proj, tr)}
        row["context"] = {}
        for c in TEST_CONTEXT_SIZES:
            at_rest, start = diag.context_at_rest(tr, diag.evaluation_context_frames(index, c, tr.num_steps))
            row["context"][str(c)] = {"at_rest": at_rest, "start": start,
                                      "prodmp": diag.rollout_errors(proj, tr, start)}
    for c in TEST_CONTEXT_SIZES:
        starts = [row["context"][str(c)]["start"] for row in rows]
        for row, pair in zip(rows, diag.ambiguity_errors(group, starts), strict=True):
            row["context"][str(c)]["ambiguity"] = pair
    return {"index": index, "seed": seed, "members": rows}


def measure_groups(task: str, indices: list[int], clock: SettleClock) -> tuple[list[dict], list[int]]:
    """:func:`group_record` of test trajectories ``indices``; a draw the simulator rejects (an element inverts at
    any material or variant) is replaced by the next derived seed, as in data generation."""
    records, rejected = [], []
    for i in indices:
        for attempt in range(MAX_ATTEMPTS):
            seed = trajectory_seed(0, "test", i, attempt)
            try:
                rec = group_record(task, i, seed, clock)
            except SimulationError as e:
                rejected.append(seed)
                print(f"  {task} seed {seed}: rejected ({e})", flush=True)
                continue
            for row in rec["members"]:
                line = f"  {task} seed {seed:>10} nu {row['nu']:+.2f}: max disp {row['largest_displacement']:.4g}"
                line += f"  rest {row['rest']:.2e}"
                if task == "tissue":
                    line += (f"  tolerance {row['tolerance']:.2e}  frame0 defl {row['frame0_deflection']:.4f} "
                             f"z extent {row['frame0_z_extent']:.4f} H  out of plane "
                             f"{row['largest_out_of_plane']:.4f}  dir {row['direction']:.2f} "
                             f"col {row['gripper_column']}")
                print(line, flush=True)
            print(f"  {task} seed {seed}: ambiguity {diag.pooled([r['ambiguity'] for r in rec['members']]):.4f}",
                  flush=True)
            records.append(rec)
            break
        else:
            raise SimulationError(f"{task} test trajectory {i}: {MAX_ATTEMPTS} seeds in a row were rejected")
    return records, rejected


def summarize(task: str, records: list[dict], rejected: list[int], settle: tuple[float, int]) -> dict:
    """The pooled figures of one task from its group records."""
    rows = [row for rec in records for row in rec["members"]]
    nus = family(task).nu_discrete
    out = {
        "seeds": [rec["seed"] for rec in records], "rejected_seeds": rejected,
        "ambiguity": diag.pooled([r["ambiguity"] for r in rows]),
        "ambiguity_per_nu": {str(nu): diag.pooled([r["ambiguity"] for r in rows if r["nu"] == nu]) for nu in nus},
        "ambiguity_anchored": diag.pooled([r["ambiguity_anchored"] for r in rows]),
        "ambiguity_anchored_per_nu": {str(nu): diag.pooled([r["ambiguity_anchored"] for r in rows if r["nu"] == nu])
                                      for nu in nus},
        "prodmp_floor": diag.pooled([r["prodmp"] for r in rows]),
        "perturb_rest_max": max(r["rest"] for r in rows),
        "median_largest_displacement": float(np.median([r["largest_displacement"] for r in rows])),
        "cpu_per_traj_s": float(np.mean([r["cpu_s"] for r in rows])),
        "first_moving_frame": [r["first_moving_frame"] for r in rows],
        "context": {c: {"at_rest": sum(r["context"][c]["at_rest"] for r in rows), "of": len(rows),
                        "ambiguity_after": diag.pooled([r["context"][c]["ambiguity"] for r in rows]),
                        "prodmp_after": diag.pooled([r["context"][c]["prodmp"] for r in rows])}
                    for c in map(str, TEST_CONTEXT_SIZES)},
    }
    if task == "tissue":
        out |= {"perturb_tol_max": max(r["tolerance"] for r in rows),
                "frame0_deflection_max": max(r["frame0_deflection"] for r in rows),
                "frame0_z_extent_max": max(r["frame0_z_extent"] for r in rows),
                "frame0_tol_change_max": max(r["frame0_tol_change"] for r in rows),
                "median_largest_out_of_plane": float(np.median([r["largest_out_of_plane"] for r in rows])),
                "settle_cpu_s": settle[0] / max(settle[1], 1), "settles": settle[1]}
        out["dataset_minutes_2_workers"] = (840 * out["cpu_per_traj_s"] + 57 * out["settle_cpu_s"]) / 2 / 60
    return out


def report(task: str, r: dict) -> None:
    print(f"{task}: ambiguity floor {r['ambiguity']:.4f} (per ν: "
          + ", ".join(f"{k}: {v:.4f}" for k, v in r["ambiguity_per_nu"].items())
          + f"), ProDMP floor {r['prodmp_floor']:.3g}, rest perturbation max {r['perturb_rest_max']:.2e}, "
          f"median largest displacement {r['median_largest_displacement']:.4g}, {r['cpu_per_traj_s']:.2f} s CPU/traj")
    print(f"{task}: anchored ambiguity (own frame 0 + mean displacement) {r['ambiguity_anchored']:.4f} (per ν: "
          + ", ".join(f"{k}: {v:.4f}" for k, v in r["ambiguity_anchored_per_nu"].items()) + ")")
    if task == "tissue":
        print(f"tissue: median largest out-of-plane displacement {r['median_largest_out_of_plane']:.4g}")
        print(f"tissue: tolerance max {r['perturb_tol_max']:.2e}, frame-0 deflection max "
              f"{r['frame0_deflection_max']:.4f} H (z extent max {r['frame0_z_extent_max']:.4f} H, change with 10x "
              f"tighter tolerances {r['frame0_tol_change_max']:.1e}), settle {r['settle_cpu_s']:.2f} s CPU x "
              f"{r['settles']}, data set estimate {r['dataset_minutes_2_workers']:.1f} min on 2 workers")
    print(f"{task}: {len(r['seeds'])} seeds, rejected draws {len(r['rejected_seeds'])}")
    print(f"{task} first moving frame: min {min(r['first_moving_frame'])} median "
          f"{int(np.median(r['first_moving_frame']))} max {max(r['first_moving_frame'])}")
    for c, v in r["context"].items():
        print(f"  C={c:>2}: at rest {v['at_rest']}/{v['of']}, ambiguity after {v['ambiguity_after']:.4f}, "
              f"ProDMP after {v['prodmp_after']:.3g}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="6 seeds instead of 30")
    ap.add_argument("--seeds", type=int, default=None, help="number of seeds (overrides --quick)")
    ap.add_argument("--shard", default=None, help="I/N: only test trajectories i with i %% N == I, records to "
                    "--out/shard_I.json (then --merge)")
    ap.add_argument("--merge", action="store_true", help="report from the shard records in --out")
    ap.add_argument("--out", default="runs/bench_tasks")
    args = ap.parse_args(argv)
    n = args.seeds or (6 if args.quick else 30)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.merge:
        shards = [json.loads(p.read_text()) for p in sorted(out.glob("shard_*.json"))]
    else:
        part, parts = (0, 1) if args.shard is None else map(int, args.shard.split("/"))
        torch.set_num_threads(1)
        clock = SettleClock()
        tissue.settled_simulator = clock
        shard = {}
        try:
            with threadpool_limits(limits=1):
                for task in TASKS:
                    print(f"{task}: test trajectories {part}::{parts} of {n} x 3 materials", flush=True)
                    records, rejected = measure_groups(task, list(range(part, n, parts)), clock)
                    shard[task] = {"records": records, "rejected": rejected}
        finally:
            tissue.settled_simulator = clock._real
        shard["settle"] = [clock.seconds, clock.count]
        if args.shard is not None:
            (out / f"shard_{part}.json").write_text(json.dumps(shard))
            print(f"wrote {out / f'shard_{part}.json'}")
            return
        shards = [shard]
    settle = (sum(s["settle"][0] for s in shards), sum(s["settle"][1] for s in shards))
    results = {task: summarize(task, sorted((r for s in shards for r in s[task]["records"]), key=lambda r: r["index"]),
                               [x for s in shards for x in s[task]["rejected"]], settle) for task in TASKS}
    for task in TASKS:
        report(task, results[task])
    (out / "bench_tasks.json").write_text(json.dumps(results, indent=1))
    p, t = results["plate"], results["tissue"]
    print(f"plate_ambiguity={p['ambiguity']:.4f} tissue_ambiguity={t['ambiguity']:.4f} "
          f"plate_prodmp_floor={p['prodmp_floor']:.3g} tissue_prodmp_floor={t['prodmp_floor']:.3g} "
          f"tissue_frame0_z_frac={t['frame0_deflection_max']:.4f} "
          f"tissue_perturb_max={max(t['perturb_rest_max'], t['perturb_tol_max']):.2e}")


if __name__ == "__main__":
    main()
