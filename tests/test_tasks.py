"""Meta-learning tasks (docs/spec.md §2): batch-cost rule, context sampling, test tasks, point-cloud context."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from fakes import fake_plate

from ltsgns_pyro.graph import AnchorGraphBuilder
from ltsgns_pyro.tasks import TEST_CONTEXT_SIZES, TaskSet, batch_size_for


def taskset(n=4, steps=40, **kw) -> TaskSet:
    return TaskSet([fake_plate(s, steps=steps) for s in range(n)], AnchorGraphBuilder.for_task("plate", 2), **kw)


def test_batch_cost_rule():
    assert batch_size_for(1, 60) == 60
    assert batch_size_for(5, 60) == 33
    assert batch_size_for(29, 60) == 9
    assert batch_size_for(29, 300) == 45


def test_training_epoch_covers_every_task_once_with_valid_context():
    ts = taskset()
    seen = []
    for b in ts.train_batches(epoch=0, batch_cost=20, seed=1):
        c = b.context_size
        assert 1 <= c <= 29
        # batch size follows the drawn C: cost of the drawn C fits the budget (last batch may be short)
        assert b.num_tasks * (0.8 + 0.2 * c) <= 20 + 1e-9 or b.num_tasks == 1
        anchors = b.anchor_steps[:, None]
        assert (b.context_steps > anchors).all() and (b.context_steps <= ts.num_steps).all()
        for row in b.context_steps:
            assert len(set(row.tolist())) == c
        torch.testing.assert_close(b.context_times, (b.context_steps - anchors).float() / ts.num_steps)
        expected = torch.stack([ts._positions(int(i))[s] for i, s in zip(b.traj_index, b.context_steps, strict=True)])
        torch.testing.assert_close(b.context_pos, expected)
        assert b.graph.num_graphs == b.num_tasks
        assert ((b.task_ids // ts.num_anchors) == b.traj_index).all()
        assert ((b.task_ids % ts.num_anchors) == b.anchor_steps).all()
        assert b.id_space == "train" and b.num_tasks_total == ts.num_train_tasks == 4 * 30
        seen += b.task_ids.tolist()
    assert sorted(seen) == list(range(ts.num_train_tasks))


def test_resampling_versus_fixed_context():
    ts = taskset()

    def contexts(epoch, resample):
        out = {}
        for b in ts.train_batches(epoch=epoch, batch_cost=20, seed=3, resample=resample):
            for tid, row in zip(b.task_ids.tolist(), b.context_steps.tolist(), strict=True):
                out[tid] = row
        return out

    a, b = contexts(0, True), contexts(1, True)
    assert a == contexts(0, True)  # deterministic in (seed, epoch)
    assert a != b  # resampled each epoch
    fa, fb = contexts(0, False), contexts(1, False)
    # fixed: a task's context for size C is the first C of one fixed permutation -> nested across epochs
    nested = [set(fa[t]) <= set(fb[t]) or set(fb[t]) <= set(fa[t]) for t in fa]
    assert all(nested)


def test_test_tasks():
    ts = taskset(n=5, steps=30)
    for c in TEST_CONTEXT_SIZES:
        batches = list(ts.test_batches(c, batch_size=2))
        assert [b.num_tasks for b in batches] == [2, 2, 1]
        assert torch.cat([b.task_ids for b in batches]).tolist() == list(range(5))  # "test" ids: the trajectory
        for b in batches:
            assert b.id_space == "test" and b.num_tasks_total == ts.num_test_tasks == 5
            assert (b.anchor_steps == 0).all() and b.context_size == c
            assert b.target_pos.shape == (b.num_tasks, 31, 16, 2)
            assert (b.context_steps >= 1).all()
    with pytest.raises(ValueError, match="context_size"):
        next(ts.test_batches(31))


def test_point_cloud_context_is_padded_and_masked():
    ts = taskset(n=2, steps=10, context="pointcloud", num_points=50)
    b = next(ts.test_batches(3))
    assert b.context_pos is None
    assert b.point_clouds.shape == (2, 3, 50, 2) and b.point_mask.all()


def test_bad_input_is_named():
    ts = taskset(n=2, steps=10)
    with pytest.raises(ValueError, match="anchor's future"):
        ts.make_batch([0], [5], np.array([[3, 6]]))
    with pytest.raises(ValueError, match="repeat"):
        ts.make_batch([0], [0], np.array([[3, 3]]))
    with pytest.raises(ValueError, match="trajectory index 7"):
        ts.make_batch([7], [0], np.array([[3]]))
    other = fake_plate(9, steps=10, n=5)
    with pytest.raises(ValueError, match="one mesh size"):
        TaskSet([fake_plate(0, steps=10), other], AnchorGraphBuilder.for_task("plate", 2))
    with pytest.raises(ValueError, match="context"):
        taskset(context="video")


def test_a_point_cloud_depends_only_on_its_keys_not_on_the_batch():
    """Seeds are derived from (seed, stream, epoch, traj, frame): the same frame gives the same cloud in any batch."""
    ts = taskset(n=3, steps=10, context="pointcloud", num_points=20)
    a = ts.make_batch([1], [0], np.array([[4, 7]]), seed=5, epoch=2)
    b = ts.make_batch([0, 1], [0, 2], np.array([[3, 7], [7, 9]]), seed=5, epoch=2, id_space="train")
    torch.testing.assert_close(a.point_clouds[0, 1], b.point_clouds[1, 0])  # traj 1, frame 7
    assert not torch.equal(a.point_clouds[0, 1], ts.make_batch([1], [0], np.array([[7]]), seed=5).point_clouds[0, 0])
    assert b.task_ids.tolist() == [0 * 10 + 0, 1 * 10 + 2] and a.task_ids.tolist() == [1]
    with pytest.raises(ValueError, match="test tasks are anchored at frame 0"):
        ts.make_batch([1], [2], np.array([[4]]))
