"""Baselines of docs/spec.md §7: MGN, MGN(M) (step models with autoregressive rollouts) and MGN(MP) (LTS-GNS, z ≡ 0).

* :class:`MeshStepModel` + :class:`MGNConfig` — the MGN step model (``use_material=True``: MGN(M))
* :func:`rollout` — T autoregressive steps from the anchor, batched, graph rebuilt with torch ops
* :func:`predict_mgn_mp`, :func:`mgn_mp_loss` — MGN(MP) on :class:`~ltsgns_pyro.model.LTSGNS`
* :class:`BaselineConfig`, :func:`preset`, :func:`load_baseline_config` — typed frozen configs (TOML),
  ``{mgn,mgn-m,mgn-mp}-{plate,tissue}-{paper,cpu,tiny}``
* :func:`train_baseline`, :func:`load_baseline` — training with atomic checkpoints and resume
* :class:`BaselinePredictor`, :func:`rollout_metrics` — full-trajectory predictions for evaluation
"""

from ltsgns_pyro.baselines.config import (
    METHODS,
    BaselineConfig,
    baseline_config_from_dict,
    load_baseline_config,
    preset,
    preset_names,
)
from ltsgns_pyro.baselines.core import EncodeProcessDecode
from ltsgns_pyro.baselines.mesh_model import MeshStepModel, MGNConfig, noisy_training_pair
from ltsgns_pyro.baselines.mgn_mp import future_batch, mgn_mp_loss, predict_mgn_mp, zero_latent
from ltsgns_pyro.baselines.normalizer import OnlineNormalizer
from ltsgns_pyro.baselines.predict import BaselinePredictor, rollout_metrics
from ltsgns_pyro.baselines.rollout import rollout
from ltsgns_pyro.baselines.states import MeshState, TrajectoryTensors
from ltsgns_pyro.baselines.train import TrainResult, load_baseline, train_baseline

__all__ = [
    "METHODS",
    "BaselineConfig",
    "BaselinePredictor",
    "EncodeProcessDecode",
    "MGNConfig",
    "MeshState",
    "MeshStepModel",
    "OnlineNormalizer",
    "TrainResult",
    "TrajectoryTensors",
    "baseline_config_from_dict",
    "future_batch",
    "load_baseline_config",
    "load_baseline",
    "mgn_mp_loss",
    "noisy_training_pair",
    "predict_mgn_mp",
    "preset",
    "preset_names",
    "rollout",
    "rollout_metrics",
    "train_baseline",
    "zero_latent",
]
