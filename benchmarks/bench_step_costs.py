"""CPU cost of one θ step per method under an experiment's claims protocol, and the step budgets it implies.

    python benchmarks/bench_step_costs.py experiments/plate.toml [--steps 40] [--warmup 5]

Each method trains from scratch on the experiment's data (``OUT/data`` of a run, or ``--data DIR``) with the
protocol's network and the middle learning rate, single-threaded; the rounds are interleaved (every method once,
then again) so that a change of the machine's speed touches all of them alike. Prints per method the median CPU
ms per step and the steps that fill ``cpu_minutes``; last line
``step_ms ltsgns=A mgn=B mgn-m=C mgn-mp=D steps ltsgns=... mgn=... mgn-m=... mgn-mp=...``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

import torch

from ltsgns_pyro.experiment import load_experiment
from ltsgns_pyro.experiment.protocol import Trainer, middle


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("file")
    ap.add_argument("--data", required=True, help="the experiment's data folder")
    ap.add_argument("--steps", type=int, default=40, help="timed steps per method and round")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_experiment(args.file)
    p = cfg.protocol
    lr = middle(p.lrs)
    noise = {"mgn": middle(p.mgn_noise), "mgn-m": middle(p.mgn_noise)}
    costs: dict[str, list[float]] = {m: [] for m in cfg.methods}
    with tempfile.TemporaryDirectory() as tmp:
        trainers = {m: Trainer(cfg, m, 0, lr, noise.get(m), Path(args.data), Path(tmp) / m) for m in cfg.methods}
        done = {}
        for m, t in trainers.items():
            done[m] = t.train_to(args.warmup)
        for _ in range(args.rounds):
            for m, t in trainers.items():
                before = done[m]
                done[m] = t.train_to(before["steps"] + args.steps)
                costs[m].append(1000 * (done[m]["cpu_s"] - before["cpu_s"]) / args.steps)
    ms = {m: statistics.median(v) for m, v in costs.items()}
    steps = {m: int(round(p.cpu_minutes * 60_000 / v / 100) * 100) for m, v in ms.items()}
    for m in cfg.methods:
        print(f"{m:7s} {ms[m]:8.1f} ms/step (rounds {', '.join(f'{x:.1f}' for x in costs[m])})  "
              f"{steps[m]} steps = {p.cpu_minutes:g} CPU-min")
    print("step_ms " + " ".join(f"{m}={ms[m]:.1f}" for m in cfg.methods) + " steps "
          + " ".join(f"{m}={steps[m]}" for m in cfg.methods))


if __name__ == "__main__":
    main()
