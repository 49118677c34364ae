"""The LTS-GNS predictor's start options: the library start (training posteriors probed against the prior
start) and a stopping rule; the default stays the prior start with a fixed count."""

from __future__ import annotations

import pytest
import torch
from fakes import fake_plate

from inference import GMMGuide, SemtruxConfig
from ltsgns_pyro.evaluate import LTSGNSPredictor
from ltsgns_pyro.evaluate.predictor import fast_target, training_library
from ltsgns_pyro.model import LTSGNS, ModelConfig
from ltsgns_pyro.tasks import TaskSet

TRAJS = [fake_plate(s) for s in range(4)]


@pytest.fixture(scope="module")
def setting():
    tasks = TaskSet(TRAJS)
    torch.manual_seed(0)
    model = LTSGNS(tasks.graphs.spec, ModelConfig(latent=16, num_blocks=2, repeats=1, decoder_hidden=16, z_dim=2))
    for p in model.parameters():
        p.requires_grad_(False)
    cfg = SemtruxConfig(num_components=2, dim=2, samples_per_component=8)
    batch = next(tasks.test_batches(5)).without_truth()
    # a "training" table: posteriors of the same tasks fitted from the prior, as a run's checkpoint holds them
    train = GMMGuide(model, len(tasks), config=cfg, seed=1)
    train.update(num_iters=30, task_ids=batch.task_ids, target=fast_target(model, batch, 0.01))
    return tasks, model, cfg, batch, training_library(train.state_dict(), max_size=8)


def test_library_start_is_an_option_and_ends_no_lower_than_the_prior_start(setting):
    tasks, model, cfg, batch, library = setting
    assert library.size == 8
    prior = LTSGNSPredictor(model, len(tasks), cfg, iters=10, calibration_samples=4)
    warm = LTSGNSPredictor(model, len(tasks), cfg, iters=10, calibration_samples=4, start="library", library=library)
    assert prior.start == "prior"
    prior.infer(batch)
    warm.infer(batch)
    assert prior.last_choice is None and warm.last_choice is not None and warm.last_result.num_iters == 10
    e_prior = torch.stack([i.elbo for i in prior.last_result.infos[-3:]]).mean(0)
    e_warm = torch.stack([i.elbo for i in warm.last_result.infos[-3:]]).mean(0)
    assert bool((e_warm >= e_prior - 1e-6 * e_prior.abs()).all()), (e_prior, e_warm)
    out = warm(batch, 2)  # the whole prediction runs with the option
    assert torch.isfinite(out.single).all() and out.draws.shape[0] == 4
    again = LTSGNSPredictor(model, len(tasks), cfg, iters=10, calibration_samples=4, start="library", library=library)
    again.infer(batch)
    assert torch.equal(again.guide.means, warm.guide.means)  # deterministic under the seed
    with pytest.raises(ValueError, match="library"):
        LTSGNSPredictor(model, len(tasks), cfg, start="library")
    with pytest.raises(ValueError, match="start"):
        LTSGNSPredictor(model, len(tasks), cfg, start="nearest")


def test_a_stopping_rule_makes_iters_an_upper_bound(setting):
    tasks, model, cfg, batch, library = setting
    from dataclasses import replace

    stop = replace(cfg, stop_rule="elbo", stop_window=6, stop_tol=0.0, stop_rel_tol=0.05)
    for start in ("prior", "library"):
        pred = LTSGNSPredictor(model, len(tasks), stop, iters=200, calibration_samples=4, start=start,
                               library=library)
        pred.infer(batch)
        assert 6 <= pred.last_result.num_iters < 200
