"""Command line interface: ``ltsgns {run,generate,show,export}``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from ltsgns_pyro.families import FAMILIES


def _sizes(text: str) -> tuple[int, int, int]:
    parts = text.split(",")
    try:
        sizes = tuple(int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--sizes: expected TRAIN,VAL,TEST integers, got {text!r}") from None
    if len(sizes) != 3 or min(sizes) < 0:
        raise argparse.ArgumentTypeError(f"--sizes: expected three non-negative integers, got {text!r}")
    return sizes  # type: ignore[return-value]


def _positive_int(text: str) -> int:
    """``--substeps``: an integer >= 1."""
    try:
        val = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--substeps: expected an integer >= 1, got {text!r}") from None
    if val < 1:
        raise argparse.ArgumentTypeError(f"--substeps: must be >= 1, got {val}")
    return val


def cmd_generate(args: argparse.Namespace) -> int:
    from ltsgns_pyro.data.generate import generate_dataset, parse_nu
    from ltsgns_pyro.data.shards import parse_shard

    shard = parse_shard(args.shard) if args.shard is not None else None
    paths = generate_dataset(
        args.task, args.out, sizes=args.sizes, seed=args.seed, nu=parse_nu(args.nu), workers=args.workers,
        substeps=args.substeps, shard=shard,
    )
    for split, p in paths.items():
        print(f"{split}: {p}")
    return 0


def cmd_merge(args: argparse.Namespace) -> int:
    from ltsgns_pyro.data.shards import merge_shards

    for split, p in merge_shards(args.dir, args.out).items():
        print(f"{split}: {p}")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from ltsgns_pyro.data.hdf5 import TrajectoryFile
    from ltsgns_pyro.viz.plot import plot_frames, save_figure

    f = TrajectoryFile(args.file, normalized=not args.world)
    tr = f[args.traj]
    frames = [int(x) for x in args.frames.split(",")] if args.frames else None
    title = f"{f.task} {f.split} #{args.traj}  ν={tr.poisson_ratio:+.2f}  E={tr.youngs_modulus:g}  seed={tr.seed}"
    fig = plot_frames(tr.mesh_pos, tr.faces, tr.collider_pos, tr.collider_faces, frames=frames, title=title)
    print(save_figure(fig, args.out))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from ltsgns_pyro.data.hdf5 import TrajectoryFile
    from ltsgns_pyro.viz.export import export_xdmf

    tr = TrajectoryFile(args.file, normalized=not args.world)[args.traj]
    for p in export_xdmf(args.out, tr.mesh_pos, tr.faces, tr.collider_pos, tr.collider_faces):
        print(p)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    """The main job on the embedded default: small plate data set and a picture of it."""
    from ltsgns_pyro.data.generate import generate_dataset
    from ltsgns_pyro.data.hdf5 import TrajectoryFile
    from ltsgns_pyro.viz.plot import plot_frames, save_figure

    out = Path(args.out)
    paths = generate_dataset("plate", out / "data", sizes=(4, 1, 1), seed=args.seed, workers=2)
    tr = TrajectoryFile(paths["train"])[0]
    fig = plot_frames(tr.mesh_pos, tr.faces, tr.collider_pos, tr.collider_faces, title="plate train #0")
    print(save_figure(fig, out / "plate_train_0.png"))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ltsgns", description="Latent Task-Specific Graph Network Simulators on Pyro")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="the main job on the embedded default (small end-to-end run)")
    r.add_argument("--out", default="runs/default", help="output folder")
    r.add_argument("--seed", type=int, default=0)
    r.set_defaults(func=cmd_run)

    g = sub.add_parser("generate", help="simulate a data set: DIR/{task}_{train,val,test}.h5")
    g.add_argument("task", choices=sorted(FAMILIES), help="task family (ltsgns_pyro.families)")
    g.add_argument("--out", required=True, help="output folder")
    g.add_argument("--sizes", type=_sizes, default=None, help="TRAIN,VAL,TEST (default: the paper's splits)")
    g.add_argument("--seed", type=int, default=0, help="base seed (each trajectory's seed is derived and stored)")
    g.add_argument("--nu", default="discrete", help="'discrete' {-0.9, 0, 0.49}, 'uniform' U[-0.9, 0.49], or a value")
    g.add_argument("--workers", type=int, default=2, help="worker processes")
    g.add_argument("--substeps", type=_positive_int, default=None,
                   help="sub-steps per frame (default: the task's, chosen by a refinement study)")
    g.add_argument("--shard", default=None, metavar="I/N", help="generate only shard I of N (0-based); see `merge`")
    g.set_defaults(func=cmd_generate)

    m = sub.add_parser("merge", help="join the shard files in DIR (generate --shard I/N) into DIR/{task}_{split}.h5")
    m.add_argument("dir", help="folder holding one complete set of shard files")
    m.add_argument("--out", default=None, help="output folder (default: DIR)")
    m.set_defaults(func=cmd_merge)

    s = sub.add_parser("show", help="draw a trajectory at a few frames to a PNG")
    s.add_argument("file")
    s.add_argument("--traj", type=int, default=0)
    s.add_argument("--out", required=True, help="PNG path")
    s.add_argument("--frames", default=None, help="comma-separated frame indices (default: 4 evenly spread)")
    s.add_argument("--world", action="store_true", help="world units instead of normalised coordinates")
    s.set_defaults(func=cmd_show)

    e = sub.add_parser("export", help="write a trajectory as an XDMF time series (ParaView)")
    e.add_argument("file")
    e.add_argument("--traj", type=int, default=0)
    e.add_argument("--out", required=True, help="XDMF path")
    e.add_argument("--world", action="store_true", help="world units instead of normalised coordinates")
    e.set_defaults(func=cmd_export)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ltsgns`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as e:
        print(f"ltsgns {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
