"""The claims protocol (docs/claims_protocol.md): one rule for every method where the paper is silent.

A grid with a ``[protocol]`` table runs this instead of the per-method budgets of :mod:`.methods`:

* **Budgets are θ-step counts** per method (``steps_*``), chosen so that every method gets the same CPU time on
  one idle core; the step costs they were derived from are recorded beside them (``step_cost_ms``). A step count
  makes a run reproducible whatever else the machine does; CPU and wall seconds are reported too.
* **One network** for every method (``latent``, ``num_blocks``, ``repeats``, ``decoder_hidden``); the decoder's
  initial output scaling that LTS-GNS uses is given to MGN(MP), the same network with z ≡ 0; LTS-GNS and MGN(MP)
  train on the same anchors (``num_anchors``).
* **The same tuning**: the learning rate from ``lrs``, chosen on validation at ``tune_fraction`` of the budget for
  seed ``tune_seed``; MGN's and MGN(M)'s training-noise σ from ``mgn_noise`` first (at the middle learning rate),
  then their learning rate at that σ. Ties go to the earlier candidate.
* **The same checkpoint rule**: validation every ``budget / validations`` steps on the first ``val_trajectories``
  validation trajectories (anchor 0; LTS-GNS with the validation context of its config after fresh inference),
  outside the budget; the test model is the best-validated one up to the budget.
* **Evaluation**: every test trajectory with mesh context; LTS-GNS's point-cloud context through the
  *mesh-trained* model on the first ``pointcloud_trajectories`` test trajectories; per-trajectory values kept for
  paired statistics; ``calibration_samples`` draws for the intervals, ``pp_samples`` for the predictive mean.
* **More training**: seed ``tune_seed`` of ``scaling_methods`` trains to ``max(scaling)`` × the budget and is
  evaluated at every ``scaling`` mark (best validation up to that mark; mesh context at ``scaling_contexts``):
  the 1× result of that seed is the same model a 1× run would select, since a run's first steps do not depend on
  its length.

Cells (:class:`Cell`) are resumable: training resumes from its checkpoint, the validation history lives in
``runs/KEY/protocol.json``, and a finished cell is ``cells/KEY.json`` (small; committed with the results, so a
grid continued on a fresh machine skips it). Several processes may work on one grid: a cell is taken by creating
``claims/KEY.claim`` and holding an ``fcntl.flock`` on it (it ends with the process, so a killed process's cell is
free again).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from ltsgns_pyro.experiment.config import LTSGNS, ExperimentConfig, ProtocolSpec
from ltsgns_pyro.experiment.results import write_text_atomic

CELLS = "cells"
CLAIMS = "claims"


@dataclass(frozen=True)
class Cell:
    """One training run of the protocol: a tuning run (``phase = "tune"``) or a grid run (``"main"``)."""

    phase: str
    method: str
    seed: int
    lr: float | None = None  # tuning runs: the candidate; main runs: None (chosen from the tuning cells)
    noise: float | None = None  # MGN / MGN(M) tuning candidate σ

    @property
    def key(self) -> str:
        if self.phase == "main":
            return f"{self.method}_s{self.seed}"
        noise = "" if self.noise is None else f"_noise{self.noise:g}"
        return f"tune_{self.method}_lr{self.lr:g}{noise}"


def budget(p: ProtocolSpec, method: str) -> int:
    """The method's θ-step budget."""
    return {"ltsgns": p.steps_ltsgns, "mgn": p.steps_mgn, "mgn-m": p.steps_mgn_m, "mgn-mp": p.steps_mgn_mp}[method]


def validate_every(p: ProtocolSpec, method: str) -> int:
    """Validation period in θ steps; every budget mark is validated too (:func:`train_with_validation`)."""
    return max(1, budget(p, method) // p.validations)


def scaling_marks(cfg: ExperimentConfig, cell: Cell) -> tuple[float, ...]:
    """Budget multiples a main cell is evaluated at (``(1.0,)`` unless it is the scaling seed of a scaling
    method)."""
    p = cfg.protocol
    if cell.seed == p.tune_seed and cell.method in p.scaling_methods:
        return tuple(sorted({1.0, *p.scaling}))
    return (1.0,)


def middle(values: tuple[float, ...]) -> float:
    return sorted(values)[len(values) // 2]


def tuning_cells(cfg: ExperimentConfig) -> list[Cell]:
    """Stage 1 of tuning (each method's first candidates). MGN / MGN(M): σ at the middle learning rate;
    others: every learning rate. Stage 2 (:func:`second_stage`) follows from the results of stage 1."""
    p = cfg.protocol
    out = []
    for m in cfg.methods:
        if m in ("mgn", "mgn-m"):
            if len(p.mgn_noise) > 1 or len(p.lrs) > 1:
                out += [Cell("tune", m, p.tune_seed, middle(p.lrs), s) for s in p.mgn_noise]
        elif len(p.lrs) > 1:
            out += [Cell("tune", m, p.tune_seed, lr) for lr in p.lrs]
    return out


def tuned(cfg: ExperimentConfig, method: str) -> bool:
    """Whether the method has more than one candidate (a single one is used without a tuning run)."""
    p = cfg.protocol
    return len(p.lrs) > 1 or (method in ("mgn", "mgn-m") and len(p.mgn_noise) > 1)


def second_stage(cfg: ExperimentConfig, method: str, out: Path) -> list[Cell] | None:
    """MGN / MGN(M): the remaining learning rates at the σ chosen in stage 1 (None while stage 1 is unfinished);
    ``[]`` for the other methods."""
    p = cfg.protocol
    if method not in ("mgn", "mgn-m"):
        return []
    first = [Cell("tune", method, p.tune_seed, middle(p.lrs), s) for s in p.mgn_noise]
    best = _best_of(first, out)
    if best is None:
        return None
    return [Cell("tune", method, p.tune_seed, lr, best.noise) for lr in p.lrs if lr != middle(p.lrs)]


def _best_of(cells: list[Cell], out: Path) -> Cell | None:
    """The cell with the lowest best validation MSE (earlier on ties); None unless all are finished."""
    if len(cells) == 1 and not read_cell(out, cells[0].key):  # a single candidate: nothing to choose, no run
        return cells[0]
    vals = []
    for c in cells:
        doc = read_cell(out, c.key)
        if doc is None:
            return None
        vals.append(doc["best_val"])
    return cells[min(range(len(cells)), key=lambda i: (vals[i], i))]


def chosen(cfg: ExperimentConfig, method: str, out: Path) -> dict[str, float] | None:
    """The tuned ``{"lr": ..., "noise": ...}`` of a method (None while its tuning is unfinished)."""
    p = cfg.protocol
    if method in ("mgn", "mgn-m"):
        rest = second_stage(cfg, method, out)
        if rest is None:
            return None
        noise = _best_of([Cell("tune", method, p.tune_seed, middle(p.lrs), s) for s in p.mgn_noise], out).noise
        cells = sorted([Cell("tune", method, p.tune_seed, middle(p.lrs), noise), *rest], key=lambda c: c.lr)
    else:
        cells = [Cell("tune", method, p.tune_seed, lr) for lr in p.lrs]
    best = _best_of(cells, out)
    if best is None:
        return None
    return {"lr": best.lr, **({} if best.noise is None else {"noise": best.noise})}


class SanityGateFailed(RuntimeError):
    """A method's tuned run does not beat "nothing moves" on validation: find out why before spending the grid."""


def sanity_gate(cfg: ExperimentConfig, method: str, out: Path) -> None:
    """Refuse the grid runs of ``method`` unless its chosen tuning run beats "nothing moves" on validation."""
    hyper = chosen(cfg, method, out)
    if hyper is None or not cfg.protocol.sanity_gate or not tuned(cfg, method):
        return
    p = cfg.protocol
    key = Cell("tune", method, p.tune_seed, hyper["lr"], hyper.get("noise")).key
    doc = read_cell(out, key)
    if not doc["best_val"] < doc["val_nothing_moves"]:
        raise SanityGateFailed(
            f"sanity gate: {method}'s best tuning run {key} has validation MSE {doc['best_val']:.4g}, not below "
            f"nothing moves ({doc['val_nothing_moves']:.4g}); find out why before its grid runs"
        )


def main_cells(cfg: ExperimentConfig) -> list[Cell]:
    return [Cell("main", m, s) for s in cfg.seeds for m in cfg.methods]


def read_cell(out: Path, key: str) -> dict[str, Any] | None:
    p = out / CELLS / f"{key}.json"
    return json.loads(p.read_text()) if p.exists() else None


# ---------------------------------------------------------------------------------------------- method configs


def network(p: ProtocolSpec) -> dict[str, int]:
    """The protocol's network fields that are set (0 keeps the method's own)."""
    return {k: v for k in ("latent", "num_blocks", "repeats", "decoder_hidden") if (v := getattr(p, k))}


def ltsgns_config(cfg: ExperimentConfig, lr: float):
    """The LTS-GNS run config under the protocol (network, anchors, learning rate; mesh context in training)."""
    p = cfg.protocol
    rc = cfg.ltsgns
    model = replace(rc.model, **network(p), decoder_init_scale=p.decoder_init_scale)
    data = replace(rc.data, context="mesh", num_anchors=p.num_anchors, max_val_trajectories=p.val_trajectories)
    train = replace(rc.train, lr=lr, validate_every=0, max_wall_s=0.0, checkpoint_every_steps=p.checkpoint_every,
                    epochs=10**6)
    ev = replace(rc.eval, iters=p.eval_iters, contexts=tuple(cfg.contexts), samples=p.pp_samples,
                 calibration_samples=p.calibration_samples)
    return replace(rc, model=model, data=data, train=train, eval=ev)


def baseline_config(cfg: ExperimentConfig, method: str, seed: int, lr: float, noise: float | None):
    """The baseline config under the protocol: the preset ``{method}-{task}-{size}`` with the protocol's network,
    learning rate, σ and anchors."""
    from ltsgns_pyro.baselines import preset

    p = cfg.protocol
    bc = preset(f"{method}-{cfg.task}-{cfg.baselines.size}")
    mgn = replace(bc.mgn, **network(p), **({} if noise is None else {"noise_std": noise}))
    mp = replace(ltsgns_config(cfg, lr).model)
    return replace(bc, mgn=mgn, mp=mp, lr=lr, seed=seed, max_wall_s=None, num_anchors=p.num_anchors,
                   checkpoint_every=p.checkpoint_every, log_every=min(bc.log_every, p.checkpoint_every))


# ------------------------------------------------------------------------------------------------ train + validate


class DivergedError(RuntimeError):
    """Training of a cell diverged (non-finite loss); the cell records it and ends."""


@dataclass
class Trainer:
    """Train one method in chunks to a step count, validate it, and hand out its checkpoint."""

    cfg: ExperimentConfig
    method: str
    seed: int
    lr: float
    noise: float | None
    data: Path
    run_dir: Path

    def __post_init__(self) -> None:
        self.train_dir = self.run_dir / "train"
        self._val = None
        self._train_trajs = None

    # checkpoint file of the method's training loop
    @property
    def checkpoint(self) -> Path:
        return self.train_dir / ("last.pt" if self.method == LTSGNS else "checkpoint.pt")

    def train_to(self, steps: int) -> dict[str, float]:
        """Train (resuming) to ``steps`` θ steps in all; returns ``{"steps", "cpu_s", "wall_s"}`` of the run."""
        if self.method == LTSGNS:
            from ltsgns_pyro.train import train

            rc = ltsgns_config(self.cfg, self.lr)
            rc = replace(rc, train=replace(rc.train, max_steps=steps))
            r = train(rc, self.data, self.train_dir, seed=self.seed, resume=True, progress=False, log=lambda s: None)
            if r.diverged:
                raise DivergedError(f"{self.method} seed {self.seed}: {r.diverged}")
            return {"steps": r.steps, "cpu_s": r.cpu_s, "wall_s": r.train_s}
        from ltsgns_pyro.baselines import train_baseline

        bc = replace(baseline_config(self.cfg, self.method, self.seed, self.lr, self.noise), num_steps=steps)
        r = train_baseline(bc, self._training_trajectories(), self.train_dir, resume=True)
        return {"steps": r.step, "cpu_s": r.cpu_s, "wall_s": r.wall_s}

    def _training_trajectories(self):
        if self._train_trajs is None:
            from ltsgns_pyro.data.hdf5 import TrajectoryFile

            self._train_trajs = list(TrajectoryFile(self.data / f"{self.cfg.task}_train.h5"))
        return self._train_trajs

    def predictor(self, checkpoint: Path, tasks, eval_seed: int):
        """The evaluation predictor of the model in ``checkpoint`` (a copy of the training checkpoint)."""
        if self.method == LTSGNS:
            from ltsgns_pyro.train.checkpoint import load_checkpoint
            from ltsgns_pyro.train.evaluation import model_from_checkpoint
            from ltsgns_pyro.train.loop import make_predictor

            rc = ltsgns_config(self.cfg, self.lr)
            model = model_from_checkpoint(tasks, rc, load_checkpoint(checkpoint))
            return make_predictor(model, len(tasks), rc, eval_seed)
        from ltsgns_pyro.baselines import load_baseline
        from ltsgns_pyro.evaluate import BaselineTaskPredictor

        return BaselineTaskPredictor(load_baseline(checkpoint), tasks)

    def validation_tasks(self):
        if self._val is None:
            from ltsgns_pyro.train.components import load_tasks

            rc = ltsgns_config(self.cfg, self.lr)
            self._val = load_tasks(self.data, rc, "val", context="mesh",
                                   max_trajectories=self.cfg.protocol.val_trajectories)
        return self._val

    def nothing_moves(self) -> float:
        """Rollout MSE of "nothing moves" on the validation trajectories (the sanity gate's reference)."""
        from ltsgns_pyro.evaluate import NothingMovesPredictor, evaluate

        val = self.validation_tasks()
        return float(evaluate([NothingMovesPredictor()], val, [1], seed=self.seed).rows[0]["rollout_mse"])

    def validate(self) -> float:
        """Rollout MSE on the validation trajectories (anchor 0) of the current checkpoint; LTS-GNS after fresh
        inference on ``val_context`` frames with ``val_iters`` iterations, one posterior sample (its training
        loop's validation rule)."""
        from ltsgns_pyro.evaluate import evaluate

        val = self.validation_tasks()
        if self.method == LTSGNS:
            from ltsgns_pyro.train.checkpoint import load_checkpoint
            from ltsgns_pyro.train.evaluation import model_from_checkpoint
            from ltsgns_pyro.train.loop import validate

            rc = ltsgns_config(self.cfg, self.lr)
            rc = replace(rc, eval=replace(rc.eval, calibration_samples=2))  # the validation MSE needs no intervals
            return validate(model_from_checkpoint(val, rc, load_checkpoint(self.checkpoint)), val, rc, self.seed)
        c = min(self.cfg.ltsgns.train.val_context, val.num_steps)  # the baselines ignore the context
        res = evaluate([self.predictor(self.checkpoint, val, self.seed)], val, [c], samples=1, seed=self.seed)
        return float(res.rows[0]["rollout_mse"])


def train_with_validation(trainer: Trainer, total: int, every: int, log: Callable[[str], None],
                          extra: tuple[int, ...] = ()) -> dict[str, Any]:
    """Train to ``total`` steps, validating every ``every`` steps (and at ``total`` and the ``extra`` steps, the
    budget marks: they fall on the schedule when the budget is a multiple of it); keeps a snapshot of every
    new best (``runs/KEY/snapshots/stepN.pt``). The history is ``runs/KEY/protocol.json``: a killed run resumes
    from it and the training checkpoint and ends as an uninterrupted one would."""
    state_path = trainer.run_dir / "protocol.json"
    state = json.loads(state_path.read_text()) if state_path.exists() else {"validations": []}
    snaps = trainer.run_dir / "snapshots"
    snaps.mkdir(parents=True, exist_ok=True)
    marks = sorted({*range(every, total + 1, every), total, *(m for m in extra if 0 < m <= total)})
    done = {v["step"] for v in state["validations"]}
    best = min((v["val_mse"] for v in state["validations"]), default=float("inf"))
    if state.get("diverged"):
        return state
    for m in marks:
        if m in done:
            continue
        try:
            info = trainer.train_to(m)
        except (DivergedError, FloatingPointError) as e:  # a finding of this run: it stops, the cell is still done
            state["diverged"] = f"step <= {m}: {e}"
            write_text_atomic(state_path, json.dumps(state, indent=1) + "\n")
            log(f"  diverged before step {m}: {e}")
            return state
        if info["steps"] != m:
            raise RuntimeError(f"training stopped at step {info['steps']}, expected {m}")
        v0 = time.perf_counter()
        mse = trainer.validate()
        mse = mse if math.isfinite(mse) else math.inf  # a blown-up rollout is the worst score, never a best
        entry = {"step": m, "val_mse": mse, "cpu_s": info["cpu_s"], "wall_s": info["wall_s"],
                 "val_s": time.perf_counter() - v0}
        if mse < best:  # a new best: keep this checkpoint (written before the history names it)
            best = mse
            tmp = snaps / f".step{m}.pt.tmp"
            shutil.copyfile(trainer.checkpoint, tmp)
            os.replace(tmp, snaps / f"step{m}.pt")
        state["validations"].append(entry)
        write_text_atomic(state_path, json.dumps(state, indent=1) + "\n")
        log(f"  step {m}/{total}: validation MSE {mse:.4g} (CPU {info['cpu_s']:.0f} s)")
    return state


def best_up_to(validations: list[dict[str, Any]], step: int) -> dict[str, Any] | None:
    """The best-validated entry with ``step <= step`` (the earliest on ties); None when none has a finite MSE."""
    eligible = [v for v in validations if v["step"] <= step and math.isfinite(v["val_mse"])]
    if not eligible:
        return None
    return min(eligible, key=lambda v: (v["val_mse"], v["step"]))


# ---------------------------------------------------------------------------------------------------- evaluation


def evaluate_snapshot(trainer: Trainer, snapshot: Path, log: Callable[[str], None],
                      full: bool = True) -> dict[str, Any]:
    """Test metrics of one selected model, per trajectory: mesh context on the whole split (with "nothing moves"),
    and for LTS-GNS point-cloud context through the same mesh-trained model on the first
    ``pointcloud_trajectories`` test trajectories. ``full = False`` (the extra budget marks): mesh context at
    ``scaling_contexts`` only."""
    from ltsgns_pyro.evaluate import NothingMovesPredictor, evaluate
    from ltsgns_pyro.train.components import load_tasks

    cfg, p = trainer.cfg, trainer.cfg.protocol
    rc = ltsgns_config(cfg, trainer.lr)
    out: dict[str, Any] = {}
    pc = full and trainer.method == LTSGNS and "pointcloud" in cfg.context_types
    for ctx in ("mesh", "pointcloud") if pc else ("mesh",):
        n = p.pointcloud_trajectories if ctx == "pointcloud" else 0
        tasks = load_tasks(trainer.data, rc, cfg.split, context=ctx, max_trajectories=n)
        preds = [trainer.predictor(snapshot, tasks, trainer.seed), NothingMovesPredictor()]
        contexts = tuple(cfg.contexts) if full else tuple(c for c in p.scaling_contexts if c <= tasks.num_steps)
        contexts = contexts if trainer.method == LTSGNS else contexts[:1]
        t0 = time.perf_counter()
        res = evaluate(preds, tasks, contexts, samples=p.pp_samples, batch_size=rc.eval.batch_size,
                       seed=trainer.seed)
        log(f"  evaluated {ctx} context on {len(tasks)} trajectories in {time.perf_counter() - t0:.0f} s")
        out[ctx] = {"rows": res.rows,
                    "per_trajectory": {f"{m}@C={c}": v for (m, c), v in res.per_trajectory.items()}}
    return out


# ---------------------------------------------------------------------------------------------------------- cells


def run_cell(cfg: ExperimentConfig, cell: Cell, data: Path, out: Path, log: Callable[[str], None]) -> dict:
    """Train (resuming), validate, select and (main cells) evaluate one cell; writes ``cells/KEY.json``."""
    p = cfg.protocol
    if cell.phase == "tune":
        hyper = {"lr": cell.lr, **({} if cell.noise is None else {"noise": cell.noise})}
        total = max(1, round(budget(p, cell.method) * p.tune_fraction))
    else:
        hyper = chosen(cfg, cell.method, out)
        if hyper is None:
            raise RuntimeError(f"{cell.key}: the tuning of {cell.method} is unfinished")
        total = round(budget(p, cell.method) * max(scaling_marks(cfg, cell)))
    trainer = Trainer(cfg, cell.method, cell.seed, hyper["lr"], hyper.get("noise"), data, out / "runs" / cell.key)
    t0 = time.perf_counter()
    marks = tuple(round(budget(p, cell.method) * m) for m in scaling_marks(cfg, cell)) if cell.phase == "main" else ()
    state = train_with_validation(trainer, total, validate_every(p, cell.method), log, extra=marks)
    vals = state["validations"]
    best = best_up_to(vals, total)
    doc: dict[str, Any] = {
        "key": cell.key, "phase": cell.phase, "method": cell.method, "seed": cell.seed, "hyper": hyper,
        "steps": total, "validate_every": validate_every(p, cell.method), "validations": vals,
        "best_val": math.inf if best is None else best["val_mse"], "val_nothing_moves": trainer.nothing_moves(),
        "train_cpu_s": vals[-1]["cpu_s"] if vals else 0.0, "train_wall_s": vals[-1]["wall_s"] if vals else 0.0,
        **({"diverged": state["diverged"]} if state.get("diverged") else {}),
    }
    if cell.phase == "main":
        doc["test"] = {}
        for mark in scaling_marks(cfg, cell):
            steps = round(budget(p, cell.method) * mark)
            pick = best_up_to(vals, steps)
            if pick is None:  # diverged (or never finite) before this budget: nothing to evaluate
                log(f"  budget x{mark:g}: no finite validation, not evaluated")
                continue
            snap = trainer.run_dir / "snapshots" / f"step{pick['step']}.pt"
            log(f"  budget x{mark:g}: step {pick['step']} (validation MSE {pick['val_mse']:.4g})")
            doc["test"][f"{mark:g}"] = {"selected_step": pick["step"], "budget_steps": steps,
                                        "train_cpu_s": _cpu_at(vals, steps),
                                        **evaluate_snapshot(trainer, snap, log, full=mark == 1.0)}
    doc["cell_wall_s"] = time.perf_counter() - t0
    (out / CELLS).mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / CELLS / f"{cell.key}.json", json.dumps(doc, indent=1) + "\n")
    return doc


def _cpu_at(vals: list[dict[str, Any]], steps: int) -> float:
    """Training CPU seconds when the run reached ``steps`` (the last validation entry at or before it)."""
    return max((v for v in vals if v["step"] <= steps), key=lambda v: v["step"])["cpu_s"]


# --------------------------------------------------------------------------------------------------- scheduling


_HELD: dict[str, Any] = {}  # key -> the open claim file whose flock this process holds


def try_claim(out: Path, key: str) -> bool:
    """Take cell ``key``: an exclusive ``fcntl.flock`` on ``claims/KEY.claim``, held until :func:`release` or the
    process's end (a killed process's claim ends with it; no pid is trusted)."""
    import fcntl

    d = out / CLAIMS
    d.mkdir(parents=True, exist_ok=True)
    f = open(d / f"{key}.claim", "a")  # noqa: SIM115 - held open while the claim lasts
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        return False
    _HELD[key] = f
    return True


def release(out: Path, key: str) -> None:
    """End this process's claim of ``key`` (the file stays; only its lock matters)."""
    f = _HELD.pop(key, None)
    if f is not None:
        f.close()


def pending(cfg: ExperimentConfig, out: Path) -> tuple[list[Cell], bool]:
    """The cells that can run now (tuning stages in order, main cells of tuned methods), and whether any cell is
    left at all."""
    ready, left = [], False
    for c in tuning_cells(cfg):
        if read_cell(out, c.key) is None:
            ready.append(c)
            left = True
    for m in cfg.methods:
        rest = second_stage(cfg, m, out)
        if rest is None:
            left = True
            continue
        for c in rest:
            if read_cell(out, c.key) is None:
                ready.append(c)
                left = True
    for c in main_cells(cfg):
        if read_cell(out, c.key) is not None:
            continue
        left = True
        if chosen(cfg, c.method, out) is not None:
            sanity_gate(cfg, c.method, out)
            ready.append(c)
    return ready, left


def run_protocol(cfg: ExperimentConfig, out: Path, data: Path, log: Callable[[str], None] = print,
                 poll_s: float = 30.0, max_cells: int = 0) -> int:
    """Run the protocol's cells until none is left (or ``max_cells`` cells were run by this process); several
    processes may run it on one ``out`` at once. Returns the number of cells this process finished."""
    n = 0
    while True:
        ready, left = pending(cfg, out)
        if not left:
            return n
        took = False
        for cell in ready:
            if not try_claim(out, cell.key):
                continue
            took = True
            try:
                if read_cell(out, cell.key) is None:  # another process may have finished it meanwhile
                    log(f"{cell.key}: {'resuming' if (out / 'runs' / cell.key).exists() else 'starting'}")
                    t0 = time.perf_counter()
                    run_cell(cfg, cell, data, out, log)
                    log(f"{cell.key}: done in {time.perf_counter() - t0:.0f} s")
                    n += 1
            finally:
                release(out, cell.key)
            break
        if max_cells and n >= max_cells:
            return n
        if not took:  # every ready cell is held by another process, or waits on tuning held by one
            time.sleep(poll_s)


def spec_dict(cfg: ExperimentConfig) -> dict[str, Any]:
    return asdict(cfg.protocol)


__all__ = [
    "Cell", "DivergedError", "SanityGateFailed", "Trainer", "best_up_to", "budget", "chosen", "main_cells",
    "pending", "read_cell", "run_cell", "run_protocol", "sanity_gate", "scaling_marks", "train_with_validation",
    "tuning_cells",
]
