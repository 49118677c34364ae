"""Does a trained run use its inferred latent? Rollout MSE of one trained model with z from different sources.

For the test split of DIR (anchor 0) and each C, fresh guide rows from the prior and the run's test-time
SEMTRUX iterations on the C context frames (the evaluation protocol, ``LTSGNSPredictor.infer``), then the
rollout MSE (steps 1..T, normalised coordinates) of the trajectory predicted with

* ``posterior``: one z ~ q (the reference protocol, what ``ltsgns evaluate`` reports),
* ``posterior_mean16``: the mean prediction over 16 z ~ q,
* ``prior_mean16``: the mean prediction over 16 z ~ N(0, I) (no context at all),
* ``z0``: z = 0 (the prior mean),
* ``shuffled``: one z ~ q of *another* test task (the task order rolled by one),

beside "nothing moves"; every prediction gets the boundary condition (prescribed nodes on their recorded path,
``apply_prescribed``) as in ``ltsgns evaluate``. If the latent carries the task, posterior < prior, z0 and
shuffled; if posterior ≈ z0 the model ignores z or the inference does not move q.

Usage: ``python benchmarks/bench_latent.py RUN DATA [--contexts 1,10] [--threads 1]``. Last line:
``posterior_mse=X prior_mse=Y z0_mse=Z shuffled_mse=S nothing_moves_mse=N`` at the largest C.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from ltsgns_pyro.evaluate.metrics import rollout_mse  # noqa: E402
from ltsgns_pyro.tasks import apply_prescribed  # noqa: E402
from ltsgns_pyro.train.components import load_tasks  # noqa: E402
from ltsgns_pyro.train.evaluation import model_from_checkpoint  # noqa: E402
from ltsgns_pyro.train.loop import load_run, make_predictor  # noqa: E402

SOURCES = ("posterior", "posterior_mean16", "prior_mean16", "z0", "shuffled", "nothing_moves")


def latent_sources(run: str, data: str, contexts: tuple[int, ...], seed: int = 0) -> dict[int, dict[str, float]]:
    """``{C: {source: rollout MSE over the test split}}`` (see the module docstring)."""
    cfg, ck = load_run(run)
    tasks = load_tasks(data, cfg, "test", context="mesh")
    model = model_from_checkpoint(tasks, cfg, ck)
    pred = make_predictor(model, len(tasks), cfg, seed)
    g = torch.Generator().manual_seed(seed)
    out = {}
    for c in contexts:
        sums = dict.fromkeys(SOURCES, 0.0)
        count = 0
        for batch in tasks.test_batches(c, batch_size=cfg.eval.batch_size, seed=seed):
            pred.infer(batch)
            truth = batch.target_pos
            b = truth.shape[0]
            with torch.no_grad():
                enc = model.encode(batch)
                zq = pred._z(16, batch, 1)
                prior = torch.randn(16, b, zq.shape[-1], generator=g)
                preds = {
                    "posterior": model.predict(batch, zq[0], encoding=enc),
                    "posterior_mean16": model.predict(batch, zq, encoding=enc).mean(0),
                    "prior_mean16": model.predict(batch, prior, encoding=enc).mean(0),
                    "z0": model.predict(batch, torch.zeros_like(zq[0]), encoding=enc),
                    "shuffled": model.predict(batch, zq[0].roll(1, 0), encoding=enc),
                    "nothing_moves": batch.anchor_pos.unsqueeze(1).expand_as(truth),
                }
            for k, p in preds.items():
                sums[k] += rollout_mse(apply_prescribed(p, batch), truth, batch.target_steps).sum().item()
            count += b
        out[c] = {k: v / count for k, v in sums.items()}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("data")
    ap.add_argument("--contexts", default="1,10")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    contexts = tuple(int(c) for c in args.contexts.split(","))
    res = latent_sources(args.run, args.data, contexts)
    print(f"{'C':>3} " + " ".join(f"{k:>17}" for k in SOURCES) + "   posterior vs: z0 / shuffled / prior")
    for c, r in res.items():
        ratios = f"{r['z0'] / r['posterior']:.2f}x / {r['shuffled'] / r['posterior']:.2f}x / " \
                 f"{r['prior_mean16'] / r['posterior']:.2f}x"
        print(f"{c:>3} " + " ".join(f"{r[k]:>17.4e}" for k in SOURCES) + "   " + ratios)
    r = res[max(res)]
    print(f"posterior_mse={r['posterior']:.4g} prior_mse={r['prior_mean16']:.4g} z0_mse={r['z0']:.4g} "
          f"shuffled_mse={r['shuffled']:.4g} nothing_moves_mse={r['nothing_moves']:.4g}")


if __name__ == "__main__":
    main()
