"""Run configs (docs/spec.md §7): presets from the paper's appendix table, TOML round trip, errors naming key and
file."""

from __future__ import annotations

import pytest

from ltsgns_pyro.train import PRESETS, RunConfig, load_config, preset


def test_paper_presets_follow_the_appendix_table():
    for task, decoder, cost in (("plate", 128, 60.0), ("tissue", 256, 300.0)):
        c = preset(f"{task}-paper")
        assert (c.train.batches_per_epoch, c.train.epochs, c.train.lr) == (500, 1000, 5e-4)
        assert (c.model.latent, c.model.z_dim, c.model.decoder_hidden) == (128, 8, decoder)
        assert (c.model.num_blocks, c.model.repeats, c.model.num_basis, c.model.sigma) == (5, 2, 10, 0.01)
        assert (c.train.z_samples, c.train.num_components, c.train.kl_bound) == (32, 3, 0.01)
        assert (c.train.semtrux_variant, c.train.semtrux_iters, c.train.sigma_infer) == ("SEMTRUX_FIXED", 1, 0.01)
        assert (c.data.num_anchors, c.data.batch_cost, c.data.task) == (30, cost, task)
        assert c.train.sigma_train == 1.0
    assert set(PRESETS) >= {"plate-paper", "tissue-paper", "plate-cpu", "tissue-cpu", "plate-tiny"}


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_toml_round_trip(name, tmp_path):
    c = preset(name)
    f = tmp_path / "c.toml"
    f.write_text(c.to_toml())
    back = load_config(f)
    assert back == c and back.fingerprint() == c.fingerprint()


def test_preset_with_overrides(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('preset = "plate-cpu"\n[train]\nlr = 1\nepochs = 3\n[eval]\ncontexts = [1, 2]\n')
    c = load_config(f)
    assert c.train.lr == 1.0 and isinstance(c.train.lr, float) and c.train.epochs == 3
    assert c.eval.contexts == (1, 2)
    assert c.model == preset("plate-cpu").model
    assert c != preset("plate-cpu") and c.fingerprint() != preset("plate-cpu").fingerprint()


@pytest.mark.parametrize(
    "text, words",
    [
        ("[train]\nlearning_rate = 1e-3\n", ["train.'learning_rate'", "c.toml"]),
        ("[optimizer]\nlr = 1\n", ["'optimizer'", "c.toml"]),
        ("[model]\nlatnet = 3\n", ["model.'latnet'", "c.toml"]),
        ("[train]\nepochs = 1.5\n", ["TrainConfig.epochs", "c.toml", "integer"]),
        ("[train]\nlr = -1.0\n", ["lr > 0", "c.toml"]),
        ("[data]\ncontext = 'video'\n", ["context in", "c.toml"]),
        ("[train]\nsemtrux_variant = 'EM'\n", ["semtrux_variant", "c.toml"]),
        ('preset = "plate-huge"\n', ["plate-huge"]),
    ],
)
def test_bad_files_name_key_and_file(tmp_path, text, words):
    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(ValueError) as e:
        load_config(f)
    for w in words:
        assert w in str(e.value)


def test_configs_are_frozen():
    c = RunConfig()
    with pytest.raises(AttributeError):
        c.train.lr = 1.0  # type: ignore[misc]
