"""Quantisation, coordinate keys and per-cloud pooling of sparse tensors."""

from __future__ import annotations

import pytest
import torch

from ualpr.sparse import (
    SparseTensor,
    gem_pool,
    global_avg_pool,
    global_max_pool,
    kernel_offsets,
    quantize,
)
from ualpr.sparse.tensor import decode_keys, encode_keys

DT = torch.float64


def test_keys_roundtrip_and_order() -> None:
    c = torch.tensor([[0, -3, 5, 7], [1, -100, 0, 0], [0, 2, -1, 4], [2, 0, 0, -5]])
    assert torch.equal(decode_keys(encode_keys(c)), c)
    order = torch.argsort(encode_keys(c))
    lex = sorted(range(4), key=lambda i: tuple(c[i].tolist()))
    assert order.tolist() == lex
    with pytest.raises(ValueError):
        encode_keys(torch.tensor([[0, 40000, 0, 0]]))


def test_quantize_floors_and_deduplicates() -> None:
    clouds = torch.tensor(
        [[[0.001, 0.002, 0.003], [0.004, 0.009, 0.0], [-0.001, 0.0, 0.0]],
         [[0.5, 0.5, 0.5], [0.5, 0.5, 0.5], [0.015, 0.0, 0.0]]],
        dtype=DT,
    )
    x = quantize(clouds, 0.01)
    assert x.stride == 1 and x.batch_size == 2
    expect = torch.tensor([[0, -1, 0, 0], [0, 0, 0, 0], [1, 1, 0, 0], [1, 50, 50, 50]])
    assert torch.equal(x.coords, expect)
    assert x.feats.dtype == DT and torch.equal(x.feats, torch.ones(4, 1, dtype=DT))
    y = quantize([clouds[0], clouds[1, :1]], 0.01)
    assert torch.equal(y.coords, expect[[0, 1, 3]])


def test_duplicate_coordinates_rejected() -> None:
    c = torch.tensor([[0, 1, 1, 1], [0, 0, 0, 0], [0, 1, 1, 1]])
    with pytest.raises(ValueError, match="duplicate"):
        SparseTensor.from_coords(c, torch.zeros(3, 1))


def test_kernel_offsets_order() -> None:
    off = kernel_offsets(3)
    assert off.shape == (27, 3)
    assert off[0].tolist() == [-1, -1, -1] and off[1].tolist() == [-1, -1, 0]  # z fastest
    assert off[13].tolist() == [0, 0, 0]
    assert kernel_offsets(2)[-1].tolist() == [1, 1, 1]


def _pooled_reference(x: SparseTensor, fn) -> torch.Tensor:
    return torch.stack([fn(x.feats[x.coords[:, 0] == b]) for b in range(x.batch_size)])


def test_pooling_per_cloud() -> None:
    g = torch.Generator().manual_seed(0)
    coords = torch.unique(torch.cat([torch.randint(0, 3, (60, 1), generator=g),
                                     torch.randint(-5, 5, (60, 3), generator=g)], 1), dim=0)
    feats = torch.rand(len(coords), 4, generator=g, dtype=DT) - 0.2
    x = SparseTensor.from_coords(coords, feats)
    torch.testing.assert_close(global_avg_pool(x), _pooled_reference(x, lambda f: f.mean(0)))
    torch.testing.assert_close(global_max_pool(x), _pooled_reference(x, lambda f: f.amax(0)))
    p = torch.tensor([3.0], dtype=DT, requires_grad=True)
    out = gem_pool(x, p)
    ref = _pooled_reference(x, lambda f: f.clamp(min=1e-6).pow(3.0).mean(0).pow(1 / 3.0))
    torch.testing.assert_close(out, ref)
    out.sum().backward()
    assert p.grad is not None and torch.isfinite(p.grad).all()


def test_empty_cloud_pools_to_zero() -> None:
    x = SparseTensor.from_coords(torch.tensor([[0, 0, 0, 0]]), torch.ones(1, 2), batch_size=2)
    assert torch.equal(global_avg_pool(x), torch.tensor([[1.0, 1.0], [0.0, 0.0]]))


def test_clamp_pow_matches_autograd_pow() -> None:
    from ualpr.sparse.functional import clamp_pow

    x = (torch.rand(50, 3, dtype=DT) - 0.3).requires_grad_(True)
    p = torch.tensor([2.7], dtype=DT, requires_grad=True)
    torch.autograd.gradcheck(lambda a, b: clamp_pow(a, b, 1e-6), (x, p))
    ref = x.clamp(min=1e-6).pow(p)
    torch.testing.assert_close(clamp_pow(x, p), ref)


def test_no_grad_clamp_pow_and_single_cloud_pools() -> None:
    """The in-place no-grad powering and the one-cloud sum agree with the general paths."""
    from ualpr.sparse.functional import clamp_pow

    g = torch.Generator().manual_seed(3)
    x = torch.rand(40, 3, generator=g, dtype=DT) - 0.2
    p = torch.tensor([2.5], dtype=DT, requires_grad=True)
    ref = clamp_pow(x, p)
    x0 = x.clone()
    with torch.no_grad():
        torch.testing.assert_close(clamp_pow(x, p), ref.detach())
    assert torch.equal(x, x0)  # input untouched by the in-place path
    coords = torch.cat([torch.zeros(40, 1, dtype=torch.int64),
                        torch.arange(40)[:, None].repeat(1, 3)], 1)
    one = SparseTensor.from_coords(coords, x, batch_size=1)
    two = SparseTensor.from_coords(coords, x, batch_size=2)  # cloud 1 empty: general path
    torch.testing.assert_close(global_avg_pool(one), global_avg_pool(two)[:1])
    torch.testing.assert_close(gem_pool(one, p), gem_pool(two, p)[:1])
    empty = SparseTensor.from_coords(coords[:0], x[:0], batch_size=1)
    assert torch.equal(global_avg_pool(empty), torch.zeros(1, 3, dtype=DT))
