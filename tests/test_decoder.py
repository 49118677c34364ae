"""Node decoder and trajectory head (docs/spec.md §4): split vs concat, [S, B] broadcasting, flat batches."""

from __future__ import annotations

import pytest
import torch

from ltsgns_pyro.model import ModelConfig
from ltsgns_pyro.nn import NodeDecoder, ProDMP, ProDMPParameters, TrajectoryHead

F64 = torch.float64
S, B, N, D, H, Z = 3, 2, 5, 2, 16, 8


def make_decoder(**kw) -> NodeDecoder:
    torch.manual_seed(0)
    cfg = ModelConfig()  # tau_min / tau_range have one home: ModelConfig
    args = {"latent": H, "z_dim": Z, "hidden": 32, "out_dim": D, "tau_min": cfg.tau_min, "tau_range": cfg.tau_range}
    return NodeDecoder(**{**args, **kw}).double()


def inputs(seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, N, H, generator=g, dtype=F64), torch.randn(S, B, Z, generator=g, dtype=F64)


def test_shapes_and_tau_range() -> None:
    h, z = inputs()
    out = make_decoder()(h, z)
    assert out.weights.shape == (S, B, N, D, 10)
    assert out.goal.shape == (S, B, N, D)
    assert out.tau.shape == (S, B, N)
    assert (out.tau > 0.3).all() and (out.tau < 3.3).all()
    # extreme logits stay inside (0.3, 3.3]
    dec = make_decoder()
    with torch.no_grad():
        dec.out.bias[-1] = 1e4
    assert torch.allclose(dec(h, z).tau, torch.full((S, B, N), 3.3, dtype=F64))


def test_split_equals_concat() -> None:
    h, z = inputs()
    dec = make_decoder()
    a = dec(h, z)
    dec.split_first_layer = False
    b = dec(h, z)
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y, rtol=0, atol=1e-12)
    assert a.weights.abs().max() > 0.05
    # float32 too
    dec32 = make_decoder().float()
    a32 = dec32(h.float(), z.float())
    dec32.split_first_layer = False
    for x, y in zip(a32, dec32(h.float(), z.float()), strict=True):
        torch.testing.assert_close(x, y, rtol=0, atol=1e-5)


def test_broadcast_over_samples_matches_per_sample() -> None:
    h, z = inputs()
    dec = make_decoder()
    out = dec(h, z)
    for s in range(S):
        for b in range(B):
            one = dec(h[b], z[s, b])  # [N, H] with [d]
            torch.testing.assert_close(out.weights[s, b], one.weights, rtol=0, atol=1e-12)
            torch.testing.assert_close(out.tau[s, b], one.tau, rtol=0, atol=1e-12)
    # different z give different outputs, same z the same
    assert (out.goal[0] - out.goal[1]).abs().max() > 1e-3


def test_flat_node_batch_matches_padded_layout() -> None:
    h, z = inputs()
    dec = make_decoder()
    batch = torch.arange(B).repeat_interleave(N)
    flat = dec(h.reshape(B * N, H), z, batch=batch)
    ref = dec(h, z)
    torch.testing.assert_close(flat.weights, ref.weights.reshape(S, B * N, D, 10), rtol=0, atol=1e-12)
    dec.split_first_layer = False
    flat_cat = dec(h.reshape(B * N, H), z, batch=batch)
    torch.testing.assert_close(flat_cat.tau, flat.tau, rtol=0, atol=1e-12)


def test_trajectory_head_layout_and_initial_state() -> None:
    h, z = inputs()
    dec, head = make_decoder(), TrajectoryHead(ProDMP(tau_min=ModelConfig().tau_min))
    params = dec(h, z)
    g = torch.Generator().manual_seed(2)
    y0 = torch.randn(B, N, D, generator=g, dtype=F64)
    times = torch.cat([torch.zeros(B, 1, dtype=F64), torch.rand(B, 6, generator=g, dtype=F64)], 1)  # [B, Q]
    y = head(params, y0, times)
    assert y.shape == (S, B, 7, N, D)  # [..., Q, N, D]
    torch.testing.assert_close(y[:, :, 0], y0.expand(S, B, N, D), rtol=0, atol=0)
    # equals ProDMP.positions node by node
    s, b, n, d = 2, 1, 3, 1
    ref = head.prodmp.positions(
        params.weights[s, b, n, d], params.goal[s, b, n, d], params.tau[s, b, n], y0[b, n, d], times[b]
    )
    torch.testing.assert_close(y[s, b, :, n, d], ref, rtol=0, atol=1e-12)
    # shared [Q] time grid and the flat-batch layout agree with the per-task form
    shared = head(params, y0, times[0])
    torch.testing.assert_close(shared[:, 0], y[:, 0], rtol=0, atol=1e-12)
    batch = torch.arange(B).repeat_interleave(N)
    flat_params = ProDMPParameters(*(t.flatten(1, 2) for t in params))
    flat = head(flat_params, y0.reshape(B * N, D), times, batch=batch)
    assert flat.shape == (S, 7, B * N, D)
    torch.testing.assert_close(flat, y.permute(0, 2, 1, 3, 4).reshape(S, 7, B * N, D), rtol=0, atol=1e-12)


def test_gradients_reach_z_and_parameters() -> None:
    h, z = inputs()
    dec, head = make_decoder(), TrajectoryHead(ProDMP(tau_min=ModelConfig().tau_min))
    z = z.clone().requires_grad_(True)
    y0 = torch.zeros(B, N, D, dtype=F64)
    y = head(dec(h, z), y0, torch.linspace(0, 1, 11, dtype=F64))
    (gz,) = torch.autograd.grad(y.square().sum(), z, retain_graph=True)
    assert gz.shape == z.shape and torch.isfinite(gz).all() and gz.abs().min() > 0
    # per-sample independence: sample s's output only depends on z[s]
    (g0,) = torch.autograd.grad(y[0].sum(), z, retain_graph=True)
    assert torch.equal(g0[1:], torch.zeros_like(g0[1:])) and g0[0].abs().max() > 0
    y.sum().backward()
    assert dec.first.weight.grad.abs().max() > 0 and dec.out.weight.grad.abs().max() > 0


def test_z_free_decoder() -> None:
    h, _ = inputs()
    dec = make_decoder(z_dim=0)
    out = dec(h)
    assert out.weights.shape == (B, N, D, 10)
    with pytest.raises(ValueError):
        make_decoder()(h, None)


def test_output_init_scale_scales_weight_and_goal_rows_only() -> None:
    """With the same seed, ``output_init_scale`` = s multiplies the weight/goal outputs of the untrained decoder
    by exactly s (last layer linear in its rows); tau keeps its initial values."""
    h, z = inputs()
    ref, small = make_decoder()(h, z), make_decoder(output_init_scale=0.01)(h, z)
    torch.testing.assert_close(small.weights, 0.01 * ref.weights)
    torch.testing.assert_close(small.goal, 0.01 * ref.goal)
    torch.testing.assert_close(small.tau, ref.tau)
    with pytest.raises(ValueError, match="output_init_scale"):
        make_decoder(output_init_scale=0.0)
    with pytest.raises(ValueError, match="decoder_init_scale"):
        ModelConfig(decoder_init_scale=-1.0)
