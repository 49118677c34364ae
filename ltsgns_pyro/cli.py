"""Command line interface: ``ltsgns {run,train,evaluate,experiment,generate,merge,show,export,import,
export-pickles}``."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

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


def _at_least_one(flag: str):
    """An argparse ``type`` for ``flag``: an integer >= 1, else an error naming the flag."""

    def parse(text: str) -> int:
        try:
            val = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag}: expected an integer >= 1, got {text!r}") from None
        if val < 1:
            raise argparse.ArgumentTypeError(f"{flag}: must be >= 1, got {val}")
        return val

    return parse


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


def cmd_import(args: argparse.Namespace) -> int:
    """Convert reference-format pickles (FORMAT_DIR/{name}_{train,val|eval,test}.pkl) into DIR/{task}_{split}.h5."""
    from ltsgns_pyro.data.interop import import_pickles

    report = import_pickles(args.format_dir, args.task, args.out, name=args.name, truncate=args.truncate,
                            rel_tol=args.tolerance)
    for split, p in report.paths.items():
        unknown = report.unknown_keys[split]
        visual = [k for k in report.ignored_keys[split] if k not in unknown]
        notes = [f"unknown keys ignored: {', '.join(unknown)}"] * bool(unknown)
        notes += [f"visual-only keys not stored: {', '.join(visual)}"] * bool(visual)
        note = f"  ({'; '.join(notes)})" if notes else ""
        print(f"{split}: {p}  {report.counts[split]} trajectories from {report.sources[split].name}{note}")
    if report.truncated_to is not None:
        print(f"all trajectories truncated to {report.truncated_to} steps")
    for w in report.warnings:
        print(f"warning: {w}", file=sys.stderr)
    return 0


def cmd_export_pickles(args: argparse.Namespace) -> int:
    """Write DIR/{task}_{split}.h5 as reference-format pickles FORMAT_DIR/{name}_{split}.pkl."""
    from ltsgns_pyro.data.interop import export_pickles

    paths = export_pickles(args.dir, args.out, task=args.task, name=args.name, val_name=args.val_name,
                           point_clouds=not args.no_point_clouds, seed=args.seed, metadata=not args.no_metadata)
    for split, p in paths.items():
        print(f"{split}: {p}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    """The main job on the embedded default: simulate plates, train plate-tiny, evaluate, write report.md."""
    from ltsgns_pyro.train.main_job import main_job

    torch_threads(args.threads)
    print(main_job(args.out, seed=args.seed, progress=not args.quiet))
    return 0


def _run_config(args: argparse.Namespace):
    from ltsgns_pyro.train import load_config, preset

    if (args.config is None) == (args.preset is None):
        raise ValueError("give exactly one of --config FILE or --preset NAME")
    return load_config(args.config) if args.config else preset(args.preset)


def _baseline_config(args: argparse.Namespace):
    from ltsgns_pyro.baselines import load_baseline_config, preset

    if (args.config is None) == (args.preset is None):
        raise ValueError("give exactly one of --config FILE or --preset NAME")
    return load_baseline_config(args.config) if args.config else preset(args.preset)


def cmd_train(args: argparse.Namespace) -> int:
    """Meta-train a model (docs/spec.md §7) into RUN; ``--resume`` continues from RUN/last.pt (baselines:
    checkpoint.pt)."""
    from ltsgns_pyro.train import train

    torch_threads(args.threads)
    if args.method != "ltsgns":
        if int(os.environ.get("WORLD_SIZE", "1")) > 1:
            raise ValueError(f"--method {args.method}: baselines train in one process; run it without torchrun")
        from ltsgns_pyro.train.baseline_run import train_baseline_run

        b = train_baseline_run(_baseline_config(args), args.data, args.out, seed=args.seed, method=args.method,
                               device=args.device, resume=args.resume, progress=not args.quiet)
        print(f"method={args.method} steps={b.steps} loss={b.last_loss:.4g} wall_s={b.wall_s:.1f} out={b.out_dir}")
        return 0
    r = train(_run_config(args), args.data, args.out, seed=0 if args.seed is None else args.seed,
              device=args.device, resume=args.resume,
              progress=not args.quiet)
    print(f"epochs={r.epochs} steps={r.steps} best_val_mse={r.best_val:.4g} wall_s={r.wall_s:.1f} out={r.out_dir}")
    return 3 if r.diverged else 0


def torch_threads(n: int | None) -> None:
    import torch

    if n:
        torch.set_num_threads(n)


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Evaluate a trained run on a split: eval.csv, eval.json and figures in RUN/eval_{split}_{type}/."""
    from ltsgns_pyro.train.evaluation import evaluate_run

    torch_threads(args.threads)
    contexts = tuple(int(c) for c in args.context.split(",")) if args.context else None
    out = evaluate_run(
        args.run, args.data, split=args.split, contexts=contexts, context_type=args.context_type, iters=args.iters,
        samples=args.samples, out_dir=args.out, progress=not args.quiet, method=args.method,
        prediction_dtype=args.prediction_dtype, start=args.start, stop_rule=args.stop_rule,
    )
    for r in out.rows:
        print(
            f"{r['method']:>14s} C={r['context_size']:>2d} "
            f"rollout_mse={r['rollout_mse']:.4g}±{r['rollout_mse_std']:.2g} "
            f"last_step_mse={r['last_step_mse']:.4g} coverage90={r['coverage90']:.3f}"
        )
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    """Run (or resume) an experiment grid: OUT/results.csv, OUT/summary.md, OUT/figures/; ``--workers N`` runs
    its cells in N processes (``--threads`` torch threads each). A failed cell of a parallel grid: exit 1."""
    from ltsgns_pyro.experiment import load_experiment, run_experiment
    from ltsgns_pyro.experiment.runner import CellFailed

    torch_threads(args.threads)
    try:
        results = run_experiment(load_experiment(args.file), args.out, progress=not args.quiet,
                                 workers=args.workers, threads=args.threads)
    except CellFailed as e:
        print(f"ltsgns experiment: error: {e}", file=sys.stderr)
        return 1
    print(f"results={results} summary={results.parent / 'summary.md'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ltsgns", description="Latent Task-Specific Graph Network Simulators on Pyro")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="the main job on the embedded default (small end-to-end run)")
    r.add_argument("--out", default="runs/default", help="output folder")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    r.set_defaults(func=cmd_run)

    t = sub.add_parser("train", help="meta-train LTS-GNS on DIR/{task}_{train,val}.h5 (docs/spec.md §7)")
    t.add_argument("--method", default="ltsgns", choices=["ltsgns", "mgn", "mgn-m", "mgn-mp"],
                   help="LTS-GNS or a baseline (docs/spec.md §7)")
    t.add_argument("--config", default=None, help="TOML run config (baselines: ltsgns_pyro.baselines config)")
    t.add_argument("--preset", default=None, help="named preset: plate-paper, tissue-paper, plate-cpu, tissue-cpu, "
                   "plate-tiny; baselines {mgn,mgn-m,mgn-mp}-{plate,tissue}-{paper,cpu,tiny}")
    t.add_argument("--data", required=True, help="data folder")
    t.add_argument("--out", required=True, help="run folder (checkpoints, metrics.csv)")
    t.add_argument("--seed", type=int, default=None, help="seed (default 0; baselines: the config's seed)")
    t.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    t.add_argument("--resume", action="store_true", help="continue from RUN/last.pt (baselines: RUN/checkpoint.pt)")
    t.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=cmd_train)

    v = sub.add_parser("evaluate", help="evaluate a trained run on a split (docs/spec.md §7)")
    v.add_argument("run", help="run folder")
    v.add_argument("--data", required=True, help="data folder")
    v.add_argument("--split", default="test", choices=["train", "val", "test"])
    v.add_argument("--context", default=None, help="comma-separated context sizes (default: the config's)")
    v.add_argument("--context-type", default="mesh", choices=["mesh", "pointcloud"])
    v.add_argument("--iters", type=int, default=None, help="SEMTRUX iterations (default: the config's, 100)")
    v.add_argument("--samples", type=int, default=None, help="samples of the posterior-predictive mean")
    v.add_argument("--method", default=None, help="predictor to evaluate beside 'nothing moves' (default: the run's, "
                   "ltsgns or the baseline's)")
    v.add_argument("--prediction-dtype", default="float32", choices=["float32", "bfloat16"],
                   help="LTS-GNS prediction after inference with bfloat16 matrix products (torch.autocast; faster on "
                   "CPUs with AVX512_BF16 and on GPUs; inference stays float32)")
    v.add_argument("--start", default=None, choices=["prior", "library"],
                   help="LTS-GNS test-time inference from the prior or from the training posteriors (warm start; "
                   "default: the config's, prior)")
    v.add_argument("--stop-rule", default=None, choices=["none", "elbo", "mixture"],
                   help="stop SEMTRUX early when the ELBO or the mixture stops moving; --iters is then an upper "
                   "bound (default: the config's, none)")
    v.add_argument("--out", default=None, help="output folder (default RUN/eval_{split}_{context-type})")
    v.add_argument("--threads", type=int, default=None)
    v.add_argument("--quiet", action="store_true")
    v.set_defaults(func=cmd_evaluate)

    x = sub.add_parser("experiment", help="a resumable grid of (method, seed, context type) runs from a TOML file")
    x.add_argument("file", help="experiment TOML (see experiments/)")
    x.add_argument("--out", required=True, help="output folder (results.csv, summary.md, figures/, runs/, data/)")
    x.add_argument("--workers", type=_at_least_one("--workers"), default=1,
                   help="worker processes running cells in parallel (default 1: this process)")
    x.add_argument("--threads", type=int, default=None,
                   help="torch threads per worker (default: torch's; with --workers N, torch's // N)")
    x.add_argument("--quiet", action="store_true", help="no progress bars (workers never show them)")
    x.set_defaults(func=cmd_experiment)

    g = sub.add_parser("generate", help="simulate a data set: DIR/{task}_{train,val,test}.h5")
    g.add_argument("task", choices=sorted(FAMILIES), help="task family (ltsgns_pyro.families)")
    g.add_argument("--out", required=True, help="output folder")
    g.add_argument("--sizes", type=_sizes, default=None, help="TRAIN,VAL,TEST (default: the paper's splits)")
    g.add_argument("--seed", type=int, default=0, help="base seed (each trajectory's seed is derived and stored)")
    g.add_argument("--nu", default="discrete", help="'discrete' {-0.9, 0, 0.49}, 'uniform' U[-0.9, 0.49], or a value")
    g.add_argument("--workers", type=int, default=2, help="worker processes")
    g.add_argument("--substeps", type=_at_least_one("--substeps"), default=None,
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

    i = sub.add_parser("import", help="convert reference-format pickles (the paper's code, GGNS) into "
                       "DIR/{task}_{split}.h5")
    i.add_argument("format_dir", help="folder with {name}_{train,val,test}.pkl (val may be named eval)")
    i.add_argument("--task", required=True, choices=sorted(FAMILIES), help="task family of the pickles")
    i.add_argument("--out", required=True, help="output folder")
    i.add_argument("--name", default=None, help="data-set name, the file prefix (default: deformable_plate / "
                   "tissue_manipulation, or the one prefix with a _train.pkl)")
    i.add_argument("--truncate", action="store_true", help="cut trajectories of different lengths to the shortest "
                   "(default: refuse them)")
    i.add_argument("--tolerance", type=float, default=1e-6, help="relative tolerance of 'never moves' and 'follows "
                   "the gripper' when the prescribed nodes are derived (times the mesh size; default 1e-6)")
    i.set_defaults(func=cmd_import)

    w = sub.add_parser("export-pickles", help="write DIR/{task}_{split}.h5 as reference-format pickles")
    w.add_argument("dir", help="data folder with {task}_{train,val,test}.h5")
    w.add_argument("--out", required=True, help="output folder (FORMAT_DIR)")
    w.add_argument("--task", default=None, choices=sorted(FAMILIES), help="task (default: the one in DIR)")
    w.add_argument("--name", default=None, help="data-set name, the file prefix (default: deformable_plate / "
                   "tissue_manipulation)")
    w.add_argument("--val-name", default="val", choices=["val", "eval"], help="suffix of the validation file "
                   "(GGNS: eval)")
    w.add_argument("--no-point-clouds", action="store_true", help="write no point clouds (default: the stored ones, "
                   "else drawn by the project's sampler)")
    w.add_argument("--seed", type=int, default=0, help="seed of drawn point clouds")
    w.add_argument("--no-metadata", action="store_true", help="leave out the per-trajectory 'ltsgns' entry (seed, E, "
                   "scene parameters) that lets `ltsgns import` restore the files exactly")
    w.set_defaults(func=cmd_export_pickles)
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
