"""Sparse convolutions against dense conv3d / conv_transpose3d, values and gradients, float64."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F  # noqa: N812

from ualpr.sparse import (
    KernelMapCache,
    SparseTensor,
    conv3d,
    conv_transpose3d,
    kernel_from_minkowski,
    kernel_to_minkowski,
)
from ualpr.sparse.functional import strided_coords

DT = torch.float64
GRID = (6, 8, 6)  # in units of the input stride
ORIGIN = (-4, 0, -8)  # multiples of 4, so strided outputs align with dense strided outputs


def random_sparse(batch: int, c_in: int, stride: int = 1, density: float = 0.3, seed: int = 0,
                  cache: KernelMapCache | None = None) -> SparseTensor:
    """Random occupancy of a small grid for several clouds (on the lattice of `stride`)."""
    g = torch.Generator().manual_seed(seed)
    occ = torch.rand(batch, *GRID, generator=g) < density
    idx = occ.nonzero()
    coords = idx.clone()
    for a in range(3):
        coords[:, a + 1] = idx[:, a + 1] * stride + ORIGIN[a]
    feats = torch.randn(len(coords), c_in, generator=g, dtype=DT)
    return SparseTensor.from_coords(coords, feats, stride=stride, batch_size=batch, cache=cache)


def to_dense(x: SparseTensor, grid: tuple[int, int, int] = GRID) -> torch.Tensor:
    """(B, C, X, Y, Z) dense tensor on the lattice of x.stride, origin ORIGIN."""
    out = x.feats.new_zeros(x.batch_size, x.feats.shape[1], *grid)
    s = x.stride
    i = [(x.coords[:, a + 1] - ORIGIN[a]) // s for a in range(3)]
    out[x.coords[:, 0], :, i[0], i[1], i[2]] = x.feats
    return out


def at(dense: torch.Tensor, coords: torch.Tensor, stride: int) -> torch.Tensor:
    """Rows of a dense (B, C, X, Y, Z) map (lattice `stride`, origin ORIGIN) at sparse coords."""
    i = [(coords[:, a + 1] - ORIGIN[a]) // stride for a in range(3)]
    return dense[coords[:, 0], :, i[0], i[1], i[2]]


def ours_from_dense(w: torch.Tensor) -> torch.Tensor:
    """conv3d weight (C_out, C_in, kx, ky, kz) -> our (K, C_in, C_out), z fastest."""
    c_out, c_in = w.shape[:2]
    return w.permute(2, 3, 4, 1, 0).reshape(-1, c_in, c_out).contiguous()


def leaf(t: torch.Tensor) -> torch.Tensor:
    return t.detach().clone().requires_grad_(True)


ALGOS = ["pairs", "im2col"]


def check_grads(out_s, out_d, inputs_s, inputs_d):
    """Same random cotangent on both; compare gradients."""
    r = torch.randn(out_s.shape, dtype=DT, generator=torch.Generator().manual_seed(1))
    gs = torch.autograd.grad((out_s * r).sum(), inputs_s)
    gd = torch.autograd.grad((out_d * r).sum(), inputs_d)
    return gs, gd


@pytest.mark.parametrize("algorithm", ALGOS)
@pytest.mark.parametrize("k", [1, 3, 5])
def test_submanifold_matches_dense(algorithm: str, k: int) -> None:
    torch.manual_seed(0)
    x = random_sparse(batch=3, c_in=4)
    w = torch.randn(5, 4, k, k, k, dtype=DT)
    feats, weight = leaf(x.feats), leaf(ours_from_dense(w))
    xs = x.replace(feats)
    out = conv3d(xs, weight, k, algorithm=algorithm)
    assert torch.equal(out.coords, x.coords)
    dense_in, w_d = leaf(to_dense(x)), leaf(w)
    ref = at(F.conv3d(dense_in, w_d, padding=k // 2), x.coords, 1)
    torch.testing.assert_close(out.feats, ref)
    (gf, gw), (gdi, gdw) = check_grads(out.feats, ref, (feats, weight), (dense_in, w_d))
    torch.testing.assert_close(gf, at(gdi, x.coords, 1))
    torch.testing.assert_close(gw, ours_from_dense(gdw))


@pytest.mark.parametrize("algorithm", ALGOS)
def test_even_kernel_stride_one(algorithm: str) -> None:
    """Even kernels read offsets 0..k-1 (MinkowskiEngine's convention)."""
    x = random_sparse(batch=2, c_in=3, seed=3)
    w = torch.randn(2, 3, 2, 2, 2, dtype=DT)
    out = conv3d(x, ours_from_dense(w), 2, algorithm=algorithm)
    ref = F.conv3d(F.pad(to_dense(x), (0, 1, 0, 1, 0, 1)), w)
    torch.testing.assert_close(out.feats, at(ref, x.coords, 1))


@pytest.mark.parametrize("algorithm", ALGOS)
@pytest.mark.parametrize("in_stride", [1, 2])
def test_strided_k2s2_matches_dense(algorithm: str, in_stride: int) -> None:
    x = random_sparse(batch=3, c_in=3, stride=in_stride, seed=1)
    w = torch.randn(4, 3, 2, 2, 2, dtype=DT)
    feats, weight = leaf(x.feats), leaf(ours_from_dense(w))
    out = conv3d(x.replace(feats), weight, 2, stride=2, algorithm=algorithm)
    s_out = 2 * in_stride
    assert out.stride == s_out
    # MinkowskiEngine's output coordinates: floor(c / s_out) * s_out, one per occupied cell
    expect = x.coords.clone()
    expect[:, 1:] = torch.div(expect[:, 1:], s_out, rounding_mode="floor") * s_out
    expect = torch.unique(expect, dim=0)
    assert torch.equal(out.coords, expect)
    dense_in, w_d = leaf(to_dense(x)), leaf(w)
    ref_dense = F.conv3d(dense_in, w_d, stride=2)
    ref = at(ref_dense, out.coords, s_out)
    torch.testing.assert_close(out.feats, ref)
    (gf, gw), (gdi, gdw) = check_grads(out.feats, ref, (feats, weight), (dense_in, w_d))
    torch.testing.assert_close(gf, at(gdi, x.coords, in_stride))
    torch.testing.assert_close(gw, ours_from_dense(gdw))


@pytest.mark.parametrize("algorithm", ALGOS)
def test_strided_k3s2_matches_dense(algorithm: str) -> None:
    x = random_sparse(batch=2, c_in=2, seed=2)
    w = torch.randn(3, 2, 3, 3, 3, dtype=DT)
    feats, weight = leaf(x.feats), leaf(ours_from_dense(w))
    out = conv3d(x.replace(feats), weight, 3, stride=2, algorithm=algorithm)
    dense_in, w_d = leaf(to_dense(x)), leaf(w)
    ref = at(F.conv3d(dense_in, w_d, stride=2, padding=1), out.coords, 2)
    torch.testing.assert_close(out.feats, ref)
    (gf, gw), (gdi, gdw) = check_grads(out.feats, ref, (feats, weight), (dense_in, w_d))
    torch.testing.assert_close(gf, at(gdi, x.coords, 1))
    torch.testing.assert_close(gw, ours_from_dense(gdw))


@pytest.mark.parametrize("algorithm", ALGOS)
@pytest.mark.parametrize("given_target", [False, True])
def test_transposed_k2s2_matches_dense(algorithm: str, given_target: bool) -> None:
    cache = KernelMapCache()
    fine = random_sparse(batch=3, c_in=1, seed=4, cache=cache)
    coarse_cs = strided_coords(fine, 2)
    g = torch.Generator().manual_seed(5)
    coarse = SparseTensor(torch.randn(len(coarse_cs), 3, generator=g, dtype=DT), coarse_cs, cache)
    target = None
    if given_target:  # other fine voxels: some have no parent (their output is zero)
        target = random_sparse(batch=3, c_in=1, seed=6, density=0.5, cache=cache)
    wt = torch.randn(3, 4, 2, 2, 2, dtype=DT)  # conv_transpose3d layout (C_in, C_out, ...)
    weight = leaf(wt.permute(2, 3, 4, 0, 1).reshape(8, 3, 4))
    feats = leaf(coarse.feats)
    out = conv_transpose3d(coarse.replace(feats), weight, 2, 2, target=target,
                           algorithm=algorithm)
    expect = fine if target is None else target
    assert out.stride == 1 and torch.equal(out.coords, expect.coords)
    coarse_grid = tuple(n // 2 for n in GRID)
    dense_in, w_d = leaf(to_dense(coarse, coarse_grid)), leaf(wt)
    ref = at(F.conv_transpose3d(dense_in, w_d, stride=2), out.coords, 1)
    torch.testing.assert_close(out.feats, ref)
    (gf, gw), (gdi, gdw) = check_grads(out.feats, ref, (feats, weight), (dense_in, w_d))
    torch.testing.assert_close(gf, at(gdi, coarse.coords, 2))
    torch.testing.assert_close(gw, gdw.permute(2, 3, 4, 0, 1).reshape(8, 3, 4))


def test_kernel_maps_are_built_once_and_shared() -> None:
    x = random_sparse(batch=2, c_in=2)
    w = torch.randn(27, 2, 2, dtype=DT)
    y = conv3d(x, w, 3)
    assert len(x.cache) == 1
    conv3d(y, w, 3)
    assert len(x.cache) == 1  # same coordinates, same map
    down = conv3d(y, torch.randn(8, 2, 2, dtype=DT), 2, stride=2)
    conv_transpose3d(down, torch.randn(8, 2, 2, dtype=DT), 2, 2)
    assert len(x.cache) == 2  # the transposed conv reuses the downsampling map


def test_disabled_cache_rebuilds_and_agrees() -> None:
    a = random_sparse(batch=2, c_in=2)
    b = random_sparse(batch=2, c_in=2, cache=KernelMapCache(enabled=False))
    w = torch.randn(27, 2, 3, dtype=DT)
    torch.testing.assert_close(conv3d(a, w, 3).feats, conv3d(b, w, 3).feats)
    assert len(b.cache) == 0


def test_unsorted_coordinates() -> None:
    x = random_sparse(batch=2, c_in=2, seed=7)
    perm = torch.randperm(len(x), generator=torch.Generator().manual_seed(0))
    y = SparseTensor.from_coords(x.coords[perm], x.feats[perm], batch_size=2)
    w = torch.randn(27, 2, 3, dtype=DT)
    torch.testing.assert_close(conv3d(y, w, 3).feats, conv3d(x, w, 3).feats[perm])
    wd = torch.randn(8, 2, 3, dtype=DT)
    torch.testing.assert_close(conv3d(y, wd, 2, 2).feats, conv3d(x, wd, 2, 2).feats)


@pytest.mark.parametrize("k", [2, 3, 5])
def test_minkowski_kernel_layout(k: int) -> None:
    """A kernel given in MinkowskiEngine's order (x fastest) computes the dense conv3d whose
    weight holds the same offsets."""
    x = random_sparse(batch=2, c_in=2, seed=8)
    w = torch.randn(3, 2, k, k, k, dtype=DT)
    me = w.permute(4, 3, 2, 1, 0).reshape(-1, 2, 3)  # k_me = ix + k * (iy + k * iz)
    ours = kernel_from_minkowski(me, k)
    torch.testing.assert_close(kernel_to_minkowski(ours, k), me)
    if k % 2:
        ref = F.conv3d(to_dense(x), w, padding=k // 2)
        torch.testing.assert_close(conv3d(x, ours, k).feats, at(ref, x.coords, 1))
    else:
        out = conv3d(x, ours, k, stride=k)
        ref = F.conv3d(to_dense(x), w, stride=k)
        torch.testing.assert_close(out.feats, at(ref, out.coords, k))


def test_bias_and_shape_errors() -> None:
    x = random_sparse(batch=1, c_in=2)
    b = torch.randn(3, dtype=DT)
    w = torch.randn(27, 2, 3, dtype=DT)
    torch.testing.assert_close(conv3d(x, w, 3, bias=b).feats, conv3d(x, w, 3).feats + b)
    with pytest.raises(ValueError, match="weight must be"):
        conv3d(x, torch.randn(8, 2, 3, dtype=DT), 3)


@pytest.mark.parametrize("algorithm", ALGOS)
@pytest.mark.parametrize(("k", "stride"), [(1, 1), (3, 1), (2, 2)])
def test_bias_values_and_gradients_match_dense(algorithm: str, k: int, stride: int) -> None:
    """The bias starts the output inside the kernels: values and gradients as dense conv3d."""
    x = random_sparse(batch=2, c_in=3, seed=9)
    w = torch.randn(4, 3, k, k, k, dtype=DT)
    b = torch.randn(4, dtype=DT)
    feats, weight, bias = leaf(x.feats), leaf(ours_from_dense(w)), leaf(b)
    out = conv3d(x.replace(feats), weight, k, stride=stride, bias=bias, algorithm=algorithm)
    dense_in, w_d, b_d = leaf(to_dense(x)), leaf(w), leaf(b)
    ref = at(F.conv3d(dense_in, w_d, b_d, stride=stride, padding=k // 2 if stride == 1 else 0),
             out.coords, stride)
    torch.testing.assert_close(out.feats, ref)
    gs, gd = check_grads(out.feats, ref, (feats, weight, bias), (dense_in, w_d, b_d))
    torch.testing.assert_close(gs[0], at(gd[0], x.coords, 1))
    torch.testing.assert_close(gs[1], ours_from_dense(gd[1]))
    torch.testing.assert_close(gs[2], gd[2])


@pytest.mark.parametrize("algorithm", ALGOS)
def test_transposed_bias_gradient(algorithm: str) -> None:
    cache = KernelMapCache()
    fine = random_sparse(batch=2, c_in=1, seed=10, cache=cache)
    coarse_cs = strided_coords(fine, 2)
    g = torch.Generator().manual_seed(11)
    coarse = SparseTensor(torch.randn(len(coarse_cs), 3, generator=g, dtype=DT), coarse_cs, cache)
    wt = torch.randn(3, 4, 2, 2, 2, dtype=DT)
    bt = torch.randn(4, dtype=DT)
    weight, bias, feats = leaf(wt.permute(2, 3, 4, 0, 1).reshape(8, 3, 4)), leaf(bt), leaf(
        coarse.feats)
    out = conv_transpose3d(coarse.replace(feats), weight, 2, 2, bias=bias, algorithm=algorithm)
    dense_in, w_d, b_d = leaf(to_dense(coarse, tuple(n // 2 for n in GRID))), leaf(wt), leaf(bt)
    ref = at(F.conv_transpose3d(dense_in, w_d, b_d, stride=2), out.coords, 1)
    torch.testing.assert_close(out.feats, ref)
    gs, gd = check_grads(out.feats, ref, (feats, weight, bias), (dense_in, w_d, b_d))
    torch.testing.assert_close(gs[0], at(gd[0], coarse.coords, 2))
    torch.testing.assert_close(gs[2], gd[2])


@pytest.mark.parametrize("algorithm", ALGOS)
@pytest.mark.parametrize("grad", [True, False])
def test_start_accumulates_in_place(algorithm: str, grad: bool) -> None:
    """`start` + transposed conv: the same values and gradients as adding afterwards."""
    from ualpr.sparse.functional import apply_kernel_map, transpose_map

    cache = KernelMapCache()
    fine = random_sparse(batch=2, c_in=3, seed=12, cache=cache)
    coarse_cs = strided_coords(fine, 2)
    g = torch.Generator().manual_seed(13)
    coarse = SparseTensor(torch.randn(len(coarse_cs), 3, generator=g, dtype=DT), coarse_cs, cache)
    w = leaf(torch.randn(8, 3, 4, generator=g, dtype=DT))
    side = leaf(torch.randn(len(fine), 4, generator=g, dtype=DT))
    with torch.set_grad_enabled(grad):
        ref = conv_transpose3d(coarse, w, 2, 2, algorithm=algorithm).feats + side
        start = side * 1.0  # a non-leaf, as a layer's output
        out = conv_transpose3d(coarse, w, 2, 2, algorithm=algorithm, start=start)
    assert out.feats.data_ptr() == start.data_ptr()
    torch.testing.assert_close(out.feats, ref)
    if grad:
        r = torch.randn(ref.shape, generator=g, dtype=DT)
        gs = torch.autograd.grad((out.feats * r).sum(), (w, side))
        gr = torch.autograd.grad((ref * r).sum(), (w, side))
        torch.testing.assert_close(gs, gr)
    km = transpose_map(coarse, fine.cset, (2, 2, 2), (2, 2, 2))
    with pytest.raises(ValueError, match="start must be"):
        apply_kernel_map(coarse.feats, w.detach(), km, True, start=torch.zeros(3, 4, dtype=DT))
