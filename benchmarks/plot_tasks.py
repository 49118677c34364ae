"""Pictures of the two tasks for ``docs/tasks.md``: a few scenes at each discrete material.

For each chosen scene (test-split seeds of base seed 0: the tissue's most nearly downward and sideways pushes, the
plate's first scene) and each ν ∈ {−0.9, 0, 0.49} one PNG with frames 0, T/2 and T of the ground truth (blue)
and the ν-averaged trajectory of the scene (orange wireframe: what a material-blind predictor would draw).

Usage: ``python benchmarks/plot_tasks.py [--out docs/figures]``
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from ltsgns_pyro import diagnostics as diag  # noqa: E402
from ltsgns_pyro.data.generate import trajectory_seed  # noqa: E402
from ltsgns_pyro.scenes import build_tissue_scene  # noqa: E402
from ltsgns_pyro.viz.plot import plot_frames, save_figure  # noqa: E402


def pick_tissue_seeds(count: int = 30) -> dict[str, int]:
    """Of the first ``count`` test seeds, the one whose gripper moves closest to straight down (−y) and the one
    closest to sideways (±x)."""
    seeds = [trajectory_seed(0, "test", i) for i in range(count)]
    theta = np.array([build_tissue_scene(s)[1]["direction"] for s in seeds])
    down = np.abs(theta - 1.5 * np.pi)
    side = np.minimum.reduce([np.abs(theta), np.abs(theta - np.pi), np.abs(theta - 2 * np.pi)])
    return {"down": seeds[int(np.argmin(down))], "side": seeds[int(np.argmin(side))]}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/figures")
    args = ap.parse_args(argv)
    out = Path(args.out)
    scenes = [("tissue", name, seed) for name, seed in pick_tissue_seeds().items()]
    scenes.append(("plate", "push", trajectory_seed(0, "test", 0)))
    with threadpool_limits(limits=1):
        for task, name, seed in scenes:
            group = diag.material_group(task, seed)
            mean = np.mean([tr.mesh_pos for tr in group], axis=0)
            for tr in group:
                t = tr.num_steps
                fig = plot_frames(tr.mesh_pos, tr.faces, tr.collider_pos, tr.collider_faces, [0, t // 2, t],
                                  pred_pos=mean, title=f"{task} seed {seed} ({name}), ν = {tr.poisson_ratio:g}, "
                                  f"E = {tr.youngs_modulus / 1e3:g} k (orange: ν-averaged)")
                path = save_figure(fig, out / f"{task}_{name}_nu{tr.poisson_ratio:+.2f}.png", dpi=60)
                Image.open(path).convert("RGB").quantize(64).save(path, optimize=True)  # 64 colours: small files
                print(f"wrote {path} ({path.stat().st_size // 1024} KB)", flush=True)


if __name__ == "__main__":
    main()
