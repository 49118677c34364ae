"""The project's seed streams in one place (docs/spec.md §0, determinism).

Every seeded draw in ``ltsgns_pyro`` takes its seed from :func:`stream_seed` ``(base_seed, stream, *keys)``,
i.e. :func:`inference.rng.derive_seed` (SplitMix64 key derivation) with one of the named :class:`Stream`
constants as the second key, so two kinds of draw never share a stream by accident. A new kind of draw gets a
new member here (``@unique`` refuses a reused value). The values are part of the data format: changing one
changes every generated trajectory or task draw of that kind (``TaskFamily.generator_version`` in ``families.py``).

``inference`` (which never imports ``ltsgns_pyro``) keys its per-task counter streams differently,
``derive_seed(seed, task_id, step · 0x1000 + stream)`` in :func:`inference.rng.task_normal`; those stream ids
are listed in :data:`TASK_NORMAL_STREAMS`.
"""

from __future__ import annotations

from enum import IntEnum, unique

from inference.guide import INIT_STREAM
from inference.rng import derive_seed, task_normal
from inference.semtrux.sample_selection import SAMPLE_STREAM

__all__ = ["TASK_NORMAL_STREAMS", "Stream", "derive_seed", "stream_seed", "task_normal"]


@unique
class Stream(IntEnum):
    """Second key of :func:`stream_seed`, one per kind of draw (the further keys in the comments)."""

    TRAJECTORY = 1  # data.generate: (split index, trajectory index, attempt) -> the trajectory's seed
    TRAIN_EPOCH = 11  # tasks: (epoch) -> task order and context sizes of an epoch
    FIXED_CONTEXT = 12  # tasks: (traj, anchor) -> the fixed context permutation (resample=False)
    TEST_CONTEXT = 13  # tasks: (traj, C) -> test context frames
    CLOUD = 14  # tasks: (epoch or -1 for test, traj, frame) -> one point cloud
    PRIOR = 21  # model: () -> the fixed random GMM prior's means
    THETA = 31  # train.step: (step, stream) -> the θ step's z samples
    PREDICT = 32  # evaluate.predictor: (stream, C, first task id) -> test-time z draws and predictive noise
    BASELINE = 41  # baselines.train: (step) -> a step's training pairs, anchor and input noise


#: stream ids of :func:`inference.rng.task_normal` (per task and step): GMM initialisation, SEMTRUX samples
TASK_NORMAL_STREAMS = {"guide_init": INIT_STREAM, "semtrux_samples": SAMPLE_STREAM}


def stream_seed(base_seed: int, stream: Stream, *keys: int) -> int:
    """The seed of one draw of kind ``stream``: ``derive_seed(base_seed, stream, *keys)`` (63-bit integer)."""
    if not isinstance(stream, Stream):
        raise TypeError(f"stream_seed: stream must be a seeding.Stream member, got {stream!r}")
    return derive_seed(int(base_seed), int(stream), *(int(k) for k in keys))
