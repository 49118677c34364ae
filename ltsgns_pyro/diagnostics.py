"""What a task can teach: floors of the prediction problem, measured on re-simulated ground truth.

Every figure is relative to "nothing moves" (frame 0 held, prescribed nodes on their recorded path: the
evaluation's ``NothingMovesPredictor``): a predictor's rollout MSE over frames ``start..T`` (mean over frames,
nodes and coordinates, prescribed nodes taken from the truth as every method gets them) divided by that of
nothing moves, pooled over trajectories as a ratio of sums. The ratios do not depend on the normalisation
(an isotropic scale and a shift), so they are computed on world positions.

* :func:`material_blind_prediction`: the same scene (seed, geometry, collider or gripper) re-simulated at each
  of the family's discrete materials and averaged, the best a predictor that does not know ν can do in
  expectation for discrete ν (in squared error); :func:`ambiguity_floor` is its error.
* :func:`prodmp_projection_floor`: the error of the best per-node least-squares ProDMP fit of the truth
  (``PRODMP_BASIS`` basis functions, the best of ``PRODMP_TAUS``, relative goal, zero initial velocity): what
  the model's trajectory representation cannot express.
* :func:`perturbation_sensitivity`: how much a trajectory changes under a random ``1e-4 ×`` size perturbation of
  the rest nodes and under a 10× tighter solver tolerance, relative to its largest displacement (a well-posed
  task changes by a small fraction; a bifurcation flips by order one).
* :func:`first_moving_frame` and :func:`context_at_rest`: which test contexts (the evaluation's random
  context frames) see only the rest state, and from which frame on a context can tell the material.

Re-simulations are deterministic (the generators are) and kept in memory (:data:`CACHE_SIZE` trajectories, the
least recently used dropped first; a tissue trajectory is 0.9 MB).
"""

from __future__ import annotations

import inspect
from collections import OrderedDict
from collections.abc import Sequence

import numpy as np
import torch

from ltsgns_pyro.data.hdf5 import Normalization
from ltsgns_pyro.families import family
from ltsgns_pyro.nn.prodmp import ProDMP
from ltsgns_pyro.scenes.solver import StepSolver
from ltsgns_pyro.scenes.trajectory import Trajectory
from ltsgns_pyro.seeding import Stream, stream_seed

CACHE_SIZE = 256
PRODMP_BASIS = 10
PRODMP_TAUS = tuple(np.linspace(0.3, 3.3, 31))
MOVING_TOL = 1e-3  # a frame "moves" once a free node is this fraction of the largest displacement off frame 0
_cache: OrderedDict[tuple, Trajectory] = OrderedDict()
_prodmp_basis: list[ProDMP] = []  # one instance: the basis depends on trajectory time t = frame / T only


def simulate_cached(task: str, seed: int, nu: float, **kwargs) -> Trajectory:
    """``family(task).generator(seed, nu=nu, **kwargs)`` (world coordinates), kept in the in-memory cache;
    its arrays are read-only."""
    key = (task, int(seed), float(nu), tuple(sorted(kwargs.items())))
    hit = _cache.get(key)
    if hit is not None:
        _cache.move_to_end(key)
        return hit
    tr = family(task).generator(int(seed), nu=float(nu), **kwargs)
    for arr in (tr.mesh_pos, tr.collider_pos):
        arr.setflags(write=False)
    _cache[key] = tr
    while len(_cache) > CACHE_SIZE:
        _cache.popitem(last=False)
    return tr


def resimulate(trajectory: Trajectory, nu: float | None = None, **variant: float) -> Trajectory:
    """``trajectory``'s scene simulated again (world coordinates) at Poisson's ratio ``nu`` (``None``: its own;
    E follows the family's pairing), with the generator's keyword ``variant`` s (e.g. ``rest_perturbation``);
    same seed, sub-steps and length. Cached (:func:`simulate_cached`)."""
    kw: dict = {"num_steps": trajectory.num_steps}
    if "substeps" in trajectory.params:
        kw["substeps"] = int(trajectory.params["substeps"])
    nu = float(trajectory.poisson_ratio if nu is None else nu)
    return simulate_cached(trajectory.task, int(trajectory.seed), nu, **kw, **variant)


def material_group(task: str, seed: int, **kwargs) -> list[Trajectory]:
    """The scene of ``seed`` at each of the family's discrete materials (cached), e.g. for
    :func:`ambiguity_floor`."""
    return [simulate_cached(task, seed, nu, **kwargs) for nu in family(task).nu_discrete]


def material_blind_prediction(trajectory: Trajectory, normalization: Normalization | None = None) -> np.ndarray:
    """``[T+1, N, D]``: the mean over the family's discrete materials of ``trajectory``'s scene re-simulated with
    only the material changed (the "material-blind oracle"), in the trajectory's coordinates.

    ``normalization``: the normalisation of the file the trajectory was read from (``TrajectoryFile(path)
    .normalization``) when it was read normalised (the reader's default); ``None`` for world positions (a
    generator's output, or a file read with ``normalized=False``). Where ν is one of the discrete materials,
    the re-simulation of that material must reproduce the trajectory's frame 0 (a mismatch means another
    generator version or the wrong normalisation): ``ValueError`` otherwise.

    >>> from ltsgns_pyro.scenes import generate_plate
    >>> tr = generate_plate(3, nu=0.0, num_steps=2)
    >>> blind = material_blind_prediction(tr)
    >>> blind.shape == tr.mesh_pos.shape and bool(np.allclose(blind[0], tr.mesh_pos[0]))
    True
    """
    fam = family(trajectory.task)
    runs = {nu: resimulate(trajectory, nu).mesh_pos for nu in fam.nu_discrete}
    own = runs.get(float(trajectory.poisson_ratio))
    if own is not None:
        mine = trajectory.mesh_pos[0] if normalization is None else normalization.invert(trajectory.mesh_pos[0])
        size = float(np.ptp(own[0], axis=0).max())
        if not np.allclose(mine, own[0], rtol=0.0, atol=1e-6 * size):
            raise ValueError(
                f"material_blind_prediction: {trajectory.task} seed {trajectory.seed}: the re-simulated frame 0 "
                f"differs from the trajectory's by {np.abs(mine - own[0]).max():.3g} (world units): data of another "
                "generator version, or the wrong normalization (pass the trajectory file's)")
    mean = np.mean(list(runs.values()), axis=0)
    return mean if normalization is None else normalization.apply(mean)


def nothing_moves(trajectory: Trajectory) -> np.ndarray:
    """``[T+1, N, D]``: frame 0 held, prescribed nodes on their recorded path."""
    pred = np.broadcast_to(trajectory.mesh_pos[:1], trajectory.mesh_pos.shape).copy()
    mask = trajectory.prescribed_mask
    pred[:, mask] = trajectory.mesh_pos[:, mask]
    return pred


def rollout_errors(prediction: np.ndarray, trajectory: Trajectory, start: int = 1) -> tuple[float, float]:
    """``(mse, mse_nothing_moves)`` over frames ``start..T`` (mean over frames, nodes and coordinates; prescribed
    nodes taken from the truth); ``start > T`` gives ``(0, 0)``."""
    truth = trajectory.mesh_pos
    if prediction.shape != truth.shape:
        raise ValueError(f"rollout_errors: prediction {prediction.shape} and trajectory {truth.shape} differ")
    start = max(int(start), 1)
    if start >= truth.shape[0]:
        return 0.0, 0.0
    pred = prediction.copy()
    mask = trajectory.prescribed_mask
    pred[:, mask] = truth[:, mask]
    err = float(np.mean((pred[start:] - truth[start:]) ** 2))
    ref = float(np.mean((nothing_moves(trajectory)[start:] - truth[start:]) ** 2))
    return err, ref


def pooled(pairs: Sequence[tuple[float, float]]) -> float:
    """``Σ mse / Σ mse_nothing_moves`` of :func:`rollout_errors` pairs (0 where nothing moves at all)."""
    num, den = sum(p[0] for p in pairs), sum(p[1] for p in pairs)
    return float(num / den) if den > 0 else 0.0


def ambiguity_errors(group: Sequence[Trajectory], start: int | Sequence[int] = 1,
                     anchored: bool = False) -> list[tuple[float, float]]:
    """:func:`rollout_errors` of the group's mean trajectory against each member (``start``: one for all or per
    member; ``anchored``: see :func:`ambiguity_floor`)."""
    mean = np.mean([tr.mesh_pos for tr in group], axis=0)
    shift = np.mean([tr.mesh_pos - tr.mesh_pos[:1] for tr in group], axis=0) if anchored else None
    out = []
    for m, tr in enumerate(group):
        s = start if isinstance(start, (int, np.integer)) else start[m]
        out.append(rollout_errors(tr.mesh_pos[:1] + shift if anchored else mean, tr, int(s)))
    return out


def ambiguity_floor(groups: Sequence[Sequence[Trajectory]], start: int | Sequence[Sequence[int]] = 1,
                    member: int | None = None, anchored: bool = False) -> float:
    """Rollout MSE of each group's mean trajectory against each member, over nothing moves (pooled).

    A group is one scene simulated at each discrete material (:func:`material_group`); its mean is
    :func:`material_blind_prediction`. ``start``: first frame counted, one for all or per group and member
    (e.g. after a context's first informative frame). ``member``: count only that member of every group (one
    material's floor). ``anchored``: predict each member's own frame 0 plus the mean displacement instead (a
    material-blind predictor that is given frame 0, where the gravity state already differs with the material).

    >>> from ltsgns_pyro.scenes import generate_plate
    >>> same = generate_plate(3, nu=0.0, num_steps=30)
    >>> ambiguity_floor([[same, same, same]]) < 1e-20  # the mean of equal arrays, to rounding
    True
    """
    pairs = []
    for g, group in enumerate(groups):
        errs = ambiguity_errors(group, start if isinstance(start, (int, np.integer)) else start[g], anchored)
        pairs += errs if member is None else [errs[member]]
    return pooled(pairs)


def _prodmp() -> ProDMP:
    if not _prodmp_basis:
        _prodmp_basis.append(ProDMP(num_basis=PRODMP_BASIS, tau_min=min(PRODMP_TAUS), relative_goal=True))
    return _prodmp_basis[0]


def prodmp_projection(positions: np.ndarray) -> np.ndarray:
    """``[T+1, N, D]``: the best per-node least-squares ProDMP fit of ``positions [T+1, N, D]`` — frame 0 as the
    start, zero initial velocity, relative goal and ``PRODMP_BASIS`` weights per coordinate, the time constant
    per node the best of ``PRODMP_TAUS`` (trajectory time ``t = frame / T`` as the model's)."""
    x = np.asarray(positions, dtype=np.float64)
    t1, n, d = x.shape
    mp = _prodmp()
    times = torch.arange(t1, dtype=torch.float64) / (t1 - 1)
    target = (x - x[:1]).reshape(t1, n * d)[1:]
    best_err, best = np.full(n, np.inf), np.zeros_like(x)
    for tau in PRODMP_TAUS:
        h = mp.basis((times / tau).clamp(0.0, mp.s_max)).numpy()[1:]  # [T, W + 1]: weights and goal
        coef, *_ = np.linalg.lstsq(h, target, rcond=None)
        fit = (h @ coef).reshape(t1 - 1, n, d)
        err = ((fit - (x[1:] - x[:1])) ** 2).sum(axis=(0, 2))
        better = err < best_err
        best_err[better] = err[better]
        best[1:, better] = x[:1, better] + fit[:, better]
    best[0] = x[0]
    return best


def prodmp_projection_floor(trajectories: Sequence[Trajectory], start: int | Sequence[int] = 1) -> float:
    """Rollout MSE of :func:`prodmp_projection` of each trajectory over nothing moves (pooled); ``start``: first
    frame counted, one for all or per trajectory.

    >>> import torch
    >>> from dataclasses import replace
    >>> from ltsgns_pyro.scenes import generate_plate
    >>> tr = generate_plate(3, num_steps=20)
    >>> mp, times = ProDMP(num_basis=10, tau_min=0.3), torch.linspace(0, 1, 21, dtype=torch.float64)
    >>> w = torch.randn(81, 2, 10, dtype=torch.float64) * 0.1
    >>> y = mp.positions(w, torch.zeros(81, 2, dtype=torch.float64), torch.full((81, 1), 0.6, dtype=torch.float64),
    ...                  torch.as_tensor(tr.mesh_pos[0], dtype=torch.float64), times)  # [N, D, T+1]
    >>> made = replace(tr, mesh_pos=y.permute(2, 0, 1).numpy())
    >>> prodmp_projection_floor([made]) < 1e-12
    True
    """
    pairs = []
    for i, tr in enumerate(trajectories):
        s = start if isinstance(start, (int, np.integer)) else start[i]
        pairs.append(rollout_errors(prodmp_projection(tr.mesh_pos), tr, int(s)))
    return pooled(pairs)


def largest_displacement(trajectory: Trajectory) -> float:
    """The largest distance of any recorded node from its frame-0 position."""
    x = trajectory.mesh_pos
    return float(np.linalg.norm(x - x[:1], axis=-1).max())


def perturbation_sensitivity(trajectory: Trajectory, rest_perturbation: float = 1e-4,
                             rtol_factor: float = 0.1) -> dict[str, float]:
    """How much ``trajectory`` (world coordinates, as its generator gives it) changes, as the largest node
    distance over all frames divided by its :func:`largest_displacement`:

    * ``"rest"``: its scene re-simulated with the rest nodes perturbed by ``rest_perturbation ×`` the body size
      (the generator's ``rest_perturbation``);
    * ``"tolerance"`` (generators with a ``solver_rtol``, the tissue): re-simulated with the linear solver's
      and the settle's tolerances ``rtol_factor ×`` theirs (the plate's solves are direct: no entry).

    >>> from ltsgns_pyro.scenes import generate_plate
    >>> sens = perturbation_sensitivity(generate_plate(3, num_steps=30))
    >>> sorted(sens), sens["rest"] < 0.01
    (['rest'], True)
    """
    scale = largest_displacement(trajectory)
    out = {}

    def change(other: Trajectory) -> float:
        return float(np.linalg.norm(other.mesh_pos - trajectory.mesh_pos, axis=-1).max() / scale)

    out["rest"] = change(resimulate(trajectory, rest_perturbation=rest_perturbation))
    tight = tight_tolerances(trajectory.task, rtol_factor)
    if tight:
        out["tolerance"] = change(resimulate(trajectory, **tight))
    return out


def tight_tolerances(task: str, factor: float = 0.1) -> dict[str, float]:
    """The generator keywords that make the family's iterative tolerances ``factor ×`` theirs: the CG tolerance
    and the settle's (the tissue); empty where the generator has none (the plate's solves are direct)."""
    params = inspect.signature(family(task).generator).parameters
    out = {}
    if "solver_rtol" in params:
        out["solver_rtol"] = StepSolver().rtol * factor
    if "settle_tol" in params:
        out["settle_tol"] = params["settle_tol"].default * factor
    return out


def first_moving_frame(trajectory: Trajectory, tol: float = MOVING_TOL) -> int:
    """The first frame at which a free node is more than ``tol ×`` the largest displacement off frame 0 (``T + 1``
    if none: the trajectory never moves)."""
    x = trajectory.mesh_pos
    free = ~trajectory.prescribed_mask
    dist = np.linalg.norm(x[:, free] - x[:1, free], axis=-1).max(axis=1)
    moving = np.flatnonzero(dist > tol * max(float(dist.max()), 1e-300))
    return int(moving[0]) if moving.size else x.shape[0]


def evaluation_context_frames(index: int, context_size: int, num_steps: int, seed: int = 0) -> np.ndarray:
    """The evaluation's context frames of test trajectory ``index`` (``TaskSet.test_plan``: ``context_size`` of
    the frames ``1..T`` drawn without replacement from the ``TEST_CONTEXT`` stream), sorted."""
    rng = np.random.default_rng(stream_seed(seed, Stream.TEST_CONTEXT, index, context_size))
    return np.sort(rng.choice(np.arange(1, num_steps + 1), size=context_size, replace=False))


def context_at_rest(trajectory: Trajectory, context: np.ndarray) -> tuple[bool, int]:
    """``(at_rest, start)``: whether every context frame precedes the trajectory's :func:`first_moving_frame`
    (the context shows only the rest state, nothing of the material), and the first frame after the first
    informative context frame (``1`` if the context is at rest: every frame remains to be predicted blind)."""
    first = first_moving_frame(trajectory)
    seen = np.asarray(context)[np.asarray(context) >= first]
    return (True, 1) if seen.size == 0 else (False, int(seen.min()) + 1)


__all__ = [
    "CACHE_SIZE", "PRODMP_BASIS", "PRODMP_TAUS", "ambiguity_errors", "ambiguity_floor", "context_at_rest",
    "evaluation_context_frames", "first_moving_frame", "largest_displacement", "material_blind_prediction",
    "material_group", "nothing_moves", "perturbation_sensitivity", "pooled", "prodmp_projection",
    "prodmp_projection_floor", "resimulate", "rollout_errors", "simulate_cached", "tight_tolerances",
]
