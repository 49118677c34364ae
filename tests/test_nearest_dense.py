"""The dense two-way search of ``ltsgns_pyro.nearest`` (docs/spec.md §5, Chamfer) at sizes where its two-level
arg-minima
run (``P1, P2 ≥ 64``, not multiples of the group sizes): exactly the brute-force minima and ``min``'s first index
on ties, for wide and clustered samples, exact ties, masked/padded clouds, NaN samples, float32 and float64,
one block or many; and the sampled search (which falls back to it for wide samples) on the same scenes."""

from __future__ import annotations

import pytest
import torch

import ltsgns_pyro.nearest as nearest


def brute(pred, cloud, mask):
    """Brute-force ``[..., P1, P2]`` squared distances, the masked one, and ``min`` both ways."""
    d2 = (pred.unsqueeze(-2) - cloud.unsqueeze(-3)).square().sum(-1)
    masked = d2 if mask is None else torch.where(mask.unsqueeze(-2), d2, torch.inf)
    return d2, masked


def scene(kind: str, dtype, dim=3, S=3, L=4, P1=101, P2=150, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(L, P1, dim, generator=g, dtype=torch.float64)
    if kind == "wide":  # prior-like: every sample its own shape, far from the cloud
        pred = 2.0 * torch.randn(S, L, P1, dim, generator=g, dtype=torch.float64) + 1.5
    else:
        pred = base + 0.01 * torch.randn(S, L, P1, dim, generator=g, dtype=torch.float64)
    cloud = base[:, torch.randint(0, P1, (P2,), generator=g)] + 0.05 * torch.randn(L, P2, dim, generator=g,
                                                                                    dtype=torch.float64)
    if kind == "clustered":  # a few tight clusters: many near-equal distances
        centres = torch.randn(4, dim, generator=g, dtype=torch.float64)
        pick = torch.randint(0, 4, (L, P2), generator=g)
        cloud = centres[pick] + 1e-3 * torch.randn(L, P2, dim, generator=g, dtype=torch.float64)
    if kind == "tied":  # integer grid points and repeated points: exact ties in both directions
        pred = torch.round(pred * 2) / 2
        cloud = torch.round(cloud * 2) / 2
        pred[..., 1::3, :] = pred[..., 0:1, :]
        cloud[:, 5:40] = cloud[:, 4:5]
    return pred.to(dtype), cloud.to(dtype)


def check_dense(pred, cloud, mask, block=None, backend="torch"):
    i_pc, i_cp, d2_cp = nearest.nearest_both_ways(pred, cloud, mask, block_elements=block, backend=backend)
    d2, masked = brute(pred, cloud, mask)
    has = (torch.ones(cloud.shape[:-1], dtype=torch.bool) if mask is None else mask).any(-1).expand(i_pc.shape[:-1])
    want_pc = masked.min(-1)
    assert torch.equal(i_pc[has], want_pc.indices[has])  # first index on ties, like min
    assert (i_pc[~has] == 0).all()
    want_cp = d2.min(-2)
    assert torch.equal(i_cp, want_cp.indices)
    assert torch.equal(d2_cp, want_cp.values)


BACKENDS = ["torch", "compiled"]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("kind", ["wide", "near", "clustered", "tied"])
@pytest.mark.parametrize("masked", [False, True])
def test_dense_two_level_equals_brute_force_min(dtype, kind, masked, backend):
    pred, cloud = scene(kind, dtype, seed=len(kind) + masked)
    mask = None
    if masked:
        mask = torch.rand(cloud.shape[:-1], generator=torch.Generator().manual_seed(1)) > 0.3
        mask[1] = False  # a cloud without real points: index 0
        mask[2, :100] = False  # the first groups of a cloud all padding
        cloud = torch.where(mask.unsqueeze(-1), cloud, 1e3)
    for block in (None, 1, 10**6):  # default, one (sample, frame) row per block, everything in one block
        check_dense(pred, cloud, mask, block, backend)
    m40 = None if mask is None else mask[..., :40]
    check_dense(pred, cloud[..., :40, :], m40, None, backend)  # fewer cloud than predicted points: other loop order


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("P1,P2,dim", [(64, 64, 2), (65, 200, 2), (300, 97, 3), (10, 500, 3), (130, 20, 3)])
def test_dense_group_padding_at_odd_sizes(P1, P2, dim, backend):
    """Sizes just at and past the group thresholds, one side small: the +inf padding never wins."""
    pred, cloud = scene("near", torch.float32, dim, S=2, L=3, P1=P1, P2=P2, seed=P1 + P2)
    check_dense(pred, cloud, None, backend=backend)
    check_dense(pred[:1], cloud, None, block=1, backend=backend)


@pytest.mark.parametrize("P1,P2", [(1, 1), (1, 9), (9, 1), (3, 5), (5, 3), (7, 8), (8, 7), (17, 33), (33, 17)])
@pytest.mark.parametrize("dim", [1, 2, 3, 4])
@pytest.mark.parametrize("masked", [False, True])
def test_compiled_search_at_small_and_odd_sizes(P1, P2, dim, masked):
    """The compiled loops' remainders (blocks of 4 points, 8 running minima), both loop orders (P1 < P2 and
    P1 > P2), the unrolled D = 2, 3 and the generic D: ``min`` both ways, bit for bit."""
    for kind in ("wide", "tied"):
        pred, cloud = scene(kind, torch.float32, dim, S=2, L=2, P1=P1, P2=P2, seed=P1 * P2 + dim)
        mask = None
        if masked:
            mask = torch.rand(cloud.shape[:-1], generator=torch.Generator().manual_seed(P1 + P2)) > 0.4
            mask[0, 0] = False  # at least one padded point
        check_dense(pred, cloud, mask, backend="compiled")


def test_compiled_search_needs_cpu_floats():
    pred, cloud = scene("near", torch.float32)
    with pytest.raises(ValueError, match="backend"):
        nearest.nearest_both_ways(pred, cloud, backend="gpu")
    with pytest.raises(ValueError, match="compiled"):
        nearest.nearest_both_ways(pred.half(), cloud.half(), backend="compiled")
    assert not nearest.compiled_applies(pred.half()) and nearest.compiled_applies(pred.double())


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dense_rows_with_nan_samples_leave_the_other_rows_exact(dtype, backend):
    pred, cloud = scene("wide", dtype, S=4, L=3)
    pred[1, 2, 7] = float("nan")
    pred[3, 0, :] = float("nan")
    pred[2, 1, 3, 0] = float("inf")  # an infinite coordinate: its distances are inf or NaN, handled like min
    i_pc, i_cp, d2_cp = nearest.nearest_both_ways(pred, cloud, backend=backend)
    d2, _ = brute(pred, cloud, None)
    ok = torch.isfinite(pred).all(-1).all(-1)  # [S, L] rows without a NaN
    assert not ok.all()
    nan_rows = torch.isnan(pred).any(-1).any(-1)
    assert torch.equal(i_pc[ok], d2.min(-1).indices[ok])
    assert torch.equal(i_cp[ok], d2.min(-2).indices[ok])
    assert torch.equal(d2_cp[ok], d2.amin(-2)[ok])
    assert torch.isnan(d2_cp[nan_rows]).all()  # a NaN point is every cloud point's "nearest": the Chamfer is NaN
    assert torch.equal(d2_cp[~ok & ~nan_rows], d2.amin(-2)[~ok & ~nan_rows])  # inf: min's answer
    assert ((i_cp >= 0) & (i_cp < pred.shape[-2])).all()
    assert ((i_pc >= 0) & (i_pc < cloud.shape[-2])).all()


@pytest.mark.parametrize("kind", ["wide", "clustered", "tied"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sampled_search_at_two_level_sizes_equals_brute_force(kind, dtype):
    """Wide samples go to the dense search; clustered and tied ones to the candidates: brute-force minima."""
    pred, cloud = scene(kind, dtype, S=5, L=3, P1=90, P2=130, seed=7)
    mask = torch.rand(cloud.shape[:-1], generator=torch.Generator().manual_seed(2)) > 0.2
    cloud = torch.where(mask.unsqueeze(-1), cloud, -1e3)
    i_pc, i_cp, d2_cp = nearest.nearest_both_ways_sampled(pred, cloud, mask)
    d2, masked = brute(pred, cloud, mask)
    got = torch.gather(masked, -1, i_pc.unsqueeze(-1)).squeeze(-1)
    assert torch.equal(got, masked.amin(-1))
    real = mask.expand(d2_cp.shape)
    assert torch.equal(d2_cp[real], d2.amin(-2)[real])
    assert torch.equal(torch.gather(d2, -2, i_cp.unsqueeze(-2)).squeeze(-2)[real], d2.amin(-2)[real])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("P1,P2", [(40, 90), (90, 40)])
def test_compiled_non_finite_frames_follow_min_exactly(dtype, P1, P2):
    """NaN/Inf in predictions *and* clouds, with padded cloud points (one of them NaN): every output is
    brute-force ``min``'s (NaN propagates, its first index wins), not only the finite rows'."""
    pred, cloud = scene("wide", dtype, S=3, L=4, P1=P1, P2=P2, seed=11)
    pred[0, 1, 5, 2] = float("nan")
    pred[1, 2, :, :] = float("nan")
    pred[2, 0, 3, 0] = float("inf")
    cloud[3, 7, 1] = float("nan")
    cloud[2, 4, 0] = float("-inf")
    mask = torch.rand(cloud.shape[:-1], generator=torch.Generator().manual_seed(3)) > 0.3
    mask[3, 7] = False  # the NaN cloud point is padding: ignored by pred -> cloud, seen by cloud -> pred
    mask[0] = False  # a cloud without real points
    i_pc, i_cp, d2_cp = nearest.nearest_both_ways(pred, cloud, mask, backend="compiled")
    d2, masked = brute(pred, cloud, mask)
    has = mask.any(-1).expand(i_pc.shape[:-1])
    assert torch.equal(i_pc[has], masked.min(-1).indices[has]) and (i_pc[~has] == 0).all()
    assert torch.equal(i_cp, d2.min(-2).indices)
    want = d2.min(-2).values
    assert torch.equal(torch.isnan(d2_cp), torch.isnan(want))
    assert torch.equal(d2_cp.nan_to_num(0.0), want.nan_to_num(0.0))  # inf stays inf: nan_to_num maps it to max
    assert torch.isnan(d2_cp).any() and torch.isinf(d2_cp).any()


def test_without_numba_every_search_is_a_torch_search(monkeypatch):
    pred, cloud = scene("near", torch.float32, S=2, L=2)
    want = nearest.nearest_both_ways(pred, cloud)
    monkeypatch.setattr(nearest, "_compiled_kernel", lambda: None)
    assert not nearest.compiled_applies(pred)
    got = nearest.nearest_both_ways(pred, cloud)
    assert all(torch.equal(a, b) for a, b in zip(want, got, strict=True))
    with pytest.raises(ValueError, match="numba"):
        nearest.nearest_both_ways(pred, cloud, backend="compiled")
