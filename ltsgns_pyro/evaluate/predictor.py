"""Predictors: given a test batch with C context frames, return predicted full trajectories and timings.

Everything :func:`~ltsgns_pyro.evaluate.evaluation.evaluate` knows about a method is the :class:`Predictor`
protocol, so baselines (MGN, MGN(M), MGN(MP)) plug in by implementing ``__call__(batch, num_samples)``.

* :class:`LTSGNSPredictor` — test-time inference (docs/spec.md §6–7): fresh guide rows from the prior, ``iters``
  SEMTRUX iterations with σ on the C context frames through the model's fast target, then the trajectory
  from one z ~ q (the reference protocol), the posterior-predictive mean over S samples, and latent predictive
  draws ``ŷ(z)`` with the noise σ of the full predictive ``ŷ(z) + σ·ε`` for the spread and the calibration.
  Options: ``start="library"`` starts each task from the training posteriors that explain its context best
  (:func:`training_library`, :mod:`inference.warm_start`), probed against the prior start, which it falls back
  to per task; a stopping rule (``SemtruxConfig.stop_rule``) makes ``iters`` an upper bound.
* :class:`NothingMovesPredictor` — the trivial reference: the anchor state held for every step, except the
  prescribed nodes, which follow their recorded path like every method's (on the plate they are the fixed
  bottom row, so this is the plain anchor state; on the tissue the gripped patch moves).

**Boundary condition.** Every predictor returns trajectories whose prescribed nodes (``batch.prescribed``)
follow their recorded path (``batch.prescribed_pos``) through :func:`~ltsgns_pyro.tasks.apply_prescribed`:
the single-sample trajectory, the mean and every predictive draw, which therefore have zero spread there.
A predictor is given the batch without the evaluation truth (``TaskBatch.without_truth``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import torch

from inference import CallableTarget, GMMGuide, SemtruxConfig, UpdateResult
from inference.gmm import GMM
from inference.warm_start import StartLibrary, library_start
from ltsgns_pyro import likelihood
from ltsgns_pyro.model import LTSGNS
from ltsgns_pyro.nn import dense, fused
from ltsgns_pyro.seeding import Stream, stream_seed
from ltsgns_pyro.tasks import TaskBatch, apply_prescribed


@dataclass
class Prediction:
    """Predicted trajectories at ``batch.target_steps``, all ``[B, Q, N, D]`` (draws ``[S, B, Q, N, D]``).

    Attributes:
        single: from one posterior sample (reference protocol).
        mean: posterior-predictive mean over S samples.
        draws: latent predictive draws ŷ(z), z ~ q, for the spread and the calibration (no observation noise),
            or None for a deterministic method.
        inference_s: wall time of inference for the batch (0 for methods without inference).
        prediction_s: wall time of predicting the single-sample trajectories of the batch.
        noise_sigma: σ of the observation noise of the full predictive ŷ(z) + σ·ε (the evaluation adds it to the
            draws for the predictive interval; 0 for a method without a noise model).
    """

    single: torch.Tensor
    mean: torch.Tensor
    draws: torch.Tensor | None
    inference_s: float
    prediction_s: float
    noise_sigma: float = 0.0


class Predictor(Protocol):
    """A method under evaluation: ``name`` and ``__call__(batch, num_samples) -> Prediction``."""

    name: str

    def __call__(self, batch: TaskBatch, num_samples: int) -> Prediction: ...


#: Cache-sized pieces of a mesh-context target evaluation on the CPU: at most this many (sample, node) rows
#: through the decoder and this many (sample, node, context frame) ProDMP queries per chunk. Measured on a tissue
#: batch (10 tasks, 361 nodes, 60 samples, one core): chunks of ~10 samples were 1.5–1.8× faster than one call
#: at C = 1…30. Point-cloud context is not chunked: its nearest-neighbour search finds candidates once per call
#: around the sample mean, and in chunks of 9 samples the tissue target got 1.45× slower at C = 10.
TARGET_CHUNK_ROWS = 2**15
TARGET_CHUNK_QUERIES = 2**20


def target_sample_chunk(batch: TaskBatch) -> int | None:
    """Samples per chunk of :func:`fast_target` for ``batch`` (:data:`TARGET_CHUNK_ROWS`, ``..._QUERIES``);
    ``None`` (one call) for point-cloud context and for a batch on an accelerator (a chunk would cost a
    device synchronisation each)."""
    if batch.context_pos is None or batch.anchor_pos.device.type != "cpu":
        return None
    rows = batch.num_tasks * batch.anchor_pos.shape[-2]
    return max(1, min(TARGET_CHUNK_ROWS // rows, TARGET_CHUNK_QUERIES // (rows * max(batch.context_size, 1))))


def fast_target(model: LTSGNS, batch: TaskBatch, sigma: float, encoding: object | None = None) -> CallableTarget:
    """``z -> log p̃(z)`` as ``model.target(batch, sigma)`` (a :class:`~inference.CallableTarget` evaluated in
    chunks of :func:`target_sample_chunk` samples), taking z on the CPU (the guide's side) to the model's
    device and back; ``encoding`` (detached here, so ∇_z never reaches θ) may be reused from the caller."""
    if encoding is None:
        with torch.no_grad():
            encoding = model.encode(batch)
    enc = type(encoding)(*(x.detach() for x in encoding))
    prior = model.prior()
    p = next(model.parameters())

    def log_p_tilde(z: torch.Tensor) -> torch.Tensor:
        zz = z.to(device=p.device, dtype=p.dtype)
        with dense.frozen_weights():  # ∇_z only: no weight gradient is computed (nn/dense.py)
            return (prior.log_prob(zz) + model.log_likelihood(batch, zz, enc, sigma)).cpu()

    return CallableTarget(log_p_tilde, sample_chunk=target_sample_chunk(batch))


def training_library(guide_state: dict[str, torch.Tensor], max_size: int = 128) -> StartLibrary:
    """The start library of a trained run: the training guide's mixtures (``checkpoint["guide"]``, the state of
    the table over the auxiliary training tasks), every task's heaviest component first, at most ``max_size``
    (:meth:`inference.warm_start.StartLibrary.from_gmm`)."""
    gmm = GMM(guide_state["log_weights"], guide_state["means"], guide_state["chol"])
    return StartLibrary.from_gmm(gmm, max_size)


class NothingMovesPredictor:
    """The anchor state held at every step ("nothing moves"); prescribed nodes on their recorded path (the
    boundary condition every method gets, module docstring)."""

    name = "nothing_moves"

    def __call__(self, batch: TaskBatch, num_samples: int) -> Prediction:
        t0 = time.perf_counter()
        q = len(batch.target_steps)
        pred = apply_prescribed(batch.anchor_pos.unsqueeze(1).expand(-1, q, -1, -1).clone(), batch)
        return Prediction(pred, pred, None, 0.0, time.perf_counter() - t0)


class LTSGNSPredictor:
    """LTS-GNS with SEMTRUX test-time inference on the batch's context.

    Args:
        model: the trained model (parameters are not changed).
        num_tasks: rows of the guide table (the split's trajectory count; task ids are trajectory indices).
        config: SEMTRUX settings at test time.
        iters: SEMTRUX iterations from the prior.
        sigma: likelihood σ at test time (paper 0.01).
        calibration_samples: predictive draws for the spread and the 90 % interval (199 gives the interval a
            nominal coverage of exactly 0.9, :func:`~ltsgns_pyro.evaluate.metrics.interval_ranks`).
        seed: seed of the guide's streams and of the posterior samples.
        prediction_dtype: ``"float32"`` or ``"bfloat16"``: the prediction after inference (encoder, decoder,
            ProDMP) under ``torch.autocast`` with bfloat16 matrix products (~1.8× faster on a CPU with
            AVX512_BF16; the predictions differ by bf16 rounding, returned in the model's dtype); SEMTRUX inference
            always runs in the model's dtype.
        start: ``"prior"`` (default: fresh prior mixtures) or ``"library"``: per task the K means of ``library``
            with the highest log p̃ on the context, with the prior start's covariances, run side by side with the
            prior start for ``probe_iters`` iterations; the one with the higher ELBO estimate continues
            (:meth:`inference.GMMGuide.update_from_starts`). Costs the library's points once and the probe's
            iterations twice.
        library: the :class:`~inference.warm_start.StartLibrary` of ``start="library"`` (:func:`training_library`).
        probe_iters: iterations of the probe of ``start="library"``.

    After each batch ``last_result`` holds the :class:`~inference.UpdateResult` (``num_iters``: iterations run,
    fewer than ``iters`` when a stopping rule ended them) and ``last_choice`` the start of each task (0 prior,
    1 library; None for the prior start).
    """

    name = "ltsgns"
    PREDICTION_DTYPES = ("float32", "bfloat16")
    STARTS = ("prior", "library")

    def __init__(
        self,
        model: LTSGNS,
        num_tasks: int,
        config: SemtruxConfig,
        iters: int = 100,
        sigma: float = 0.01,
        calibration_samples: int = 32,
        seed: int = 0,
        prediction_dtype: str = "float32",
        start: str = "prior",
        library: StartLibrary | None = None,
        probe_iters: int = 5,
    ) -> None:
        if prediction_dtype not in self.PREDICTION_DTYPES:
            raise ValueError(f"prediction_dtype: expected one of {self.PREDICTION_DTYPES}, got {prediction_dtype!r}")
        if start not in self.STARTS:
            raise ValueError(f"start: expected one of {self.STARTS}, got {start!r}")
        if start == "library" and (library is None or library.size < config.num_components):
            raise ValueError(f"start='library' needs a library of at least K={config.num_components} Gaussians")
        self.start, self.library, self.probe_iters = start, library, probe_iters
        self.last_result: UpdateResult | None = None
        self.last_choice: torch.Tensor | None = None
        self.model = model
        self.guide = GMMGuide(model, num_tasks=num_tasks, config=config, seed=seed)
        self.iters, self.sigma, self.calibration_samples, self.seed = iters, sigma, calibration_samples, seed
        self.prediction_dtype = prediction_dtype
        # the compiled passes' one-off load stays out of the first task's timing
        fused.warm_up()
        p = next(model.parameters())
        likelihood.warm_up(p.dtype, model.spec.dim)

    def infer(self, batch: TaskBatch) -> float:
        """Fresh rows from the prior (or the library start, class docstring) and at most ``iters`` SEMTRUX
        iterations; returns the wall time."""
        t0 = time.perf_counter()
        ids = batch.task_ids.cpu()
        self.guide.reset_from_prior(ids)
        self.last_result, self.last_choice = None, None
        if self.iters and batch.context_size:
            target = fast_target(self.model, batch, self.sigma)
            if self.start == "library":
                assert self.library is not None
                prior = self.guide.gmm(ids)
                warm = library_start(self.library, target, len(ids), prior.num_components, scale_tril=prior.chol)
                self.last_result, self.last_choice = self.guide.update_from_starts(
                    [prior, warm], target, ids, self.iters, self.probe_iters)
            else:
                self.last_result = self.guide.update(num_iters=self.iters, task_ids=ids, target=target)
        return time.perf_counter() - t0

    def _z(self, n: int, batch: TaskBatch, stream: int) -> torch.Tensor:
        ids = batch.task_ids.cpu()
        key = stream_seed(self.seed, Stream.PREDICT, stream, batch.context_size, int(ids[0]))
        g = torch.Generator().manual_seed(key)
        p = next(self.model.parameters())
        return self.guide.sample_latent(n, ids, g).to(device=p.device, dtype=p.dtype)

    def __call__(self, batch: TaskBatch, num_samples: int) -> Prediction:
        p = next(self.model.parameters())
        low = self.prediction_dtype == "bfloat16"
        if low and p.dtype != torch.float32:
            raise ValueError(f"prediction_dtype 'bfloat16': needs a float32 model, got {p.dtype} (autocast leaves it)")
        batch = batch.to(p.device)
        inference_s = self.infer(batch)

        def predict(z: torch.Tensor, enc: object) -> torch.Tensor:  # in the model's dtype, whatever autocast did
            return self.model.predict(batch, z, encoding=enc).to(p.dtype)

        with torch.no_grad(), torch.autocast(p.device.type, dtype=torch.bfloat16, enabled=low):
            t0 = time.perf_counter()
            enc = self.model.encode(batch)
            single = apply_prescribed(predict(self._z(1, batch, 0)[0], enc), batch)
            prediction_s = time.perf_counter() - t0
            mean = apply_prescribed(predict(self._z(num_samples, batch, 1), enc).mean(0), batch)
            draws = apply_prescribed(predict(self._z(self.calibration_samples, batch, 2), enc), batch)
        return Prediction(single, mean, draws, inference_s, prediction_s, noise_sigma=self.sigma)
