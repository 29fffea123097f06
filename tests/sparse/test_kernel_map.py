"""Kernel-map construction: the dense-grid lookup gives exactly the pairs of the sorted-window
search and of a brute-force reference, as sets, on random coordinates."""

from __future__ import annotations

import pytest
import torch

from ualpr.sparse import KernelMapCache, SparseTensor
from ualpr.sparse import kernel_map as km_mod
from ualpr.sparse.kernel_map import (
    downsample_map,
    kernel_offsets,
    lookup_map,
    submanifold_map,
    window_lookup_map,
)
from ualpr.sparse.tensor import COORD_LIMIT, CoordinateSet


def pair_set(km) -> set[tuple[int, int, int]]:
    """(in_row, out_row, offset) of every pair, the implicit identity pairs included."""
    pairs = set(zip(km.in_rows.tolist(), km.out_rows.tolist(), km.offsets.tolist()))
    if km.identity >= 0:
        pairs |= {(r, r, km.identity) for r in range(km.n_out)}
    return pairs


def brute_force(queries: CoordinateSet, table: CoordinateSet, kernel_size, step: int):
    """All (table row, query row, offset) with table = query + offset * step, by comparing every
    query with every table voxel."""
    offs = kernel_offsets(kernel_size) * step  # (K, 3)
    qc, tc = queries.coords, table.coords
    d = tc[None, :, :] - qc[:, None, :]  # (M, N, 4)
    same_batch = d[..., 0] == 0
    match = (d[..., None, 1:] == offs[None, None]).all(-1) & same_batch[..., None]  # (M, N, K)
    o, i, k = match.nonzero(as_tuple=True)
    return set(zip(i.tolist(), o.tolist(), k.tolist()))


def random_set(n: int, batch: int, stride: int, extent: int, seed: int, origin=(0, 0, 0),
               shuffle: bool = False, cache: KernelMapCache | None = None) -> CoordinateSet:
    g = torch.Generator().manual_seed(seed)
    b = torch.randint(0, batch, (n, 1), generator=g)
    xyz = torch.randint(-extent, extent + 1, (n, 3), generator=g) * stride
    xyz += torch.tensor(origin) // stride * stride
    c = torch.unique(torch.cat([b, xyz], 1), dim=0)
    if shuffle:
        c = c[torch.randperm(len(c), generator=g)]
    cache = cache if cache is not None else KernelMapCache()
    return cache.add(c, stride, batch)


KERNELS = [(1, 1, 1), (2, 2, 2), (3, 3, 3), (5, 5, 5), (3, 1, 5), (2, 3, 2)]


@pytest.mark.parametrize("kernel_size", KERNELS)
@pytest.mark.parametrize(("batch", "stride", "shuffle"),
                         [(1, 1, False), (3, 1, False), (2, 2, True), (4, 4, False), (1, 8, True)])
def test_submanifold_grid_equals_window_and_brute_force(kernel_size, batch, stride, shuffle):
    cs = random_set(300, batch, stride, extent=5, seed=stride + batch, shuffle=shuffle)
    grid = submanifold_map(cs, kernel_size, method="grid")
    window = submanifold_map(cs, kernel_size, method="window")
    ref = brute_force(cs, cs, kernel_size, stride)
    assert pair_set(window) == ref
    assert pair_set(grid) == ref
    assert grid.num_pairs() == len(ref)  # no pair stored twice
    counts = torch.bincount(grid.offsets, minlength=grid.kernel_volume).tolist()
    assert counts == grid.counts and grid.kernel_volume == len(kernel_offsets(kernel_size))
    # grouped by ascending offset; sorted by output row within an offset when rows are sorted
    assert bool((grid.offsets[1:] >= grid.offsets[:-1]).all())
    if not shuffle:
        key = grid.offsets * len(cs) + grid.out_rows
        assert bool((key[1:] > key[:-1]).all())


@pytest.mark.parametrize("kernel_size", [(2, 2, 2), (3, 3, 3)])
@pytest.mark.parametrize("shuffle", [False, True])
def test_lookup_between_sets(kernel_size, shuffle):
    """Queries on a coarse lattice, table on the fine one (strided and transposed maps)."""
    cache = KernelMapCache()
    table = random_set(400, 3, 1, extent=6, seed=1, shuffle=shuffle, cache=cache)
    queries = random_set(200, 3, 2, extent=3, seed=2, shuffle=shuffle, cache=cache)
    ref = brute_force(queries, table, kernel_size, 1)
    for method in ("grid", "window"):
        assert pair_set(lookup_map(queries, table, kernel_size, 1, method=method)) == ref


def test_downsample_map_kernel_equals_stride():
    cache = KernelMapCache()
    fine = random_set(400, 2, 1, extent=6, seed=3, cache=cache)
    x = SparseTensor(torch.zeros(len(fine), 1), fine, cache)
    from ualpr.sparse.functional import strided_coords

    coarse = strided_coords(x, 2)
    assert coarse.parents is not None and coarse.parents[0] == fine.uid  # recorded rows
    km = downsample_map(fine, coarse, (2, 2, 2), (2, 2, 2))
    assert pair_set(km) == brute_force(coarse, fine, (2, 2, 2), 1)
    key = km.offsets * len(coarse) + km.out_rows
    assert bool((key[1:] > key[:-1]).all())  # grouped by offset, sorted by output row
    # a coarse set without recorded parents (searched), shuffled, missing some parents
    keep = coarse.coords[torch.randperm(len(coarse), generator=torch.Generator().manual_seed(0))]
    other = cache.add(keep[: len(keep) * 2 // 3], 2, 2)
    km2 = downsample_map(fine, other, (2, 2, 2), (2, 2, 2))
    assert pair_set(km2) == brute_force(other, fine, (2, 2, 2), 1)


def test_coordinate_range_edges_and_far_clusters():
    """Voxels at the edges of the key range: small clusters there use the grid; clusters far
    apart in one cloud would need a huge grid, so `auto` falls back to the window search."""
    lim = COORD_LIMIT - 1
    g = torch.Generator().manual_seed(4)
    corners = torch.tensor([[lim, lim, lim], [-lim, -lim, -lim], [lim, -lim, 0]])
    pts = []
    for b, corner in enumerate(corners):
        local = torch.randint(0, 6, (80, 3), generator=g) * corner.sign().clamp(min=0).mul(-2)\
            .add(1)
        xyz = (corner + local).clamp(-lim, lim)
        pts.append(torch.cat([torch.full((80, 1), b), xyz], 1))
    c = torch.unique(torch.cat(pts), dim=0)
    near = KernelMapCache().add(c, 1, 3)
    ref = brute_force(near, near, (3, 3, 3), 1)
    assert pair_set(submanifold_map(near, (3, 3, 3), method="grid")) == ref
    far_coords = c.clone()
    far_coords[:, 0] = 0  # one cloud spanning the whole range
    far = KernelMapCache().add(torch.unique(far_coords, dim=0), 1, 1)
    assert km_mod.grid_neighbours(far, far, [(1, 0, 0)], 1) is None
    with pytest.raises(ValueError, match="too large"):
        submanifold_map(far, (3, 3, 3), method="grid")
    auto = submanifold_map(far, (3, 3, 3))
    assert pair_set(auto) == pair_set(window_lookup_map(far, far, (3, 3, 3), 1, 13))
    assert pair_set(auto) == brute_force(far, far, (3, 3, 3), 1)


def test_empty_clouds_and_empty_sets():
    c = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [2, 5, 5, 5], [2, 5, 5, 6]])
    cs = KernelMapCache().add(c, 1, 4)  # clouds 1 and 3 have no voxels
    assert pair_set(submanifold_map(cs, (3, 3, 3), method="grid")) == brute_force(
        cs, cs, (3, 3, 3), 1)
    empty = KernelMapCache().add(torch.zeros(0, 4, dtype=torch.int64), 1, 1)
    km = submanifold_map(empty, (3, 3, 3))
    assert km.num_pairs() == 0 and km.n_out == 0


def test_grid_chunks(monkeypatch):
    """With a small grid limit the clouds of a batch are looked up a few at a time."""
    cs = random_set(600, 5, 1, extent=4, seed=5, shuffle=True)
    ref = brute_force(cs, cs, (3, 3, 3), 1)
    monkeypatch.setattr(km_mod, "GRID_MAX_CELLS", 2 * 11**3)  # (9 + 2) cells per axis: 2 clouds
    monkeypatch.setattr(km_mod, "GRID_MIN_CELLS", 0)
    assert pair_set(submanifold_map(cs, (3, 3, 3), method="grid")) == ref
    monkeypatch.setattr(km_mod, "GRID_MAX_CELLS", 100)  # not even one cloud fits
    assert km_mod.grid_neighbours(cs, cs, [(1, 0, 0)], 1) is None
    assert pair_set(submanifold_map(cs, (3, 3, 3))) == ref


def test_scratch_survives_inference_mode_switches():
    """Scratch grids and convolution buffers made inside inference mode are reused outside it
    (and the reverse); a fresh thread state starts without them."""
    from ualpr.sparse import conv3d
    from ualpr.sparse.functional import release_workspace
    from ualpr.sparse.kernel_map import release_scratch

    release_scratch()
    release_workspace()
    cs = random_set(300, 2, 1, extent=5, seed=6)
    ref = brute_force(cs, cs, (3, 3, 3), 1)
    feats = torch.randn(len(cs), 4, dtype=torch.float64)
    w = torch.randn(27, 4, 5, dtype=torch.float64, requires_grad=True)
    outs = []
    for mode in (True, False, True):
        with torch.inference_mode(mode):
            assert pair_set(submanifold_map(cs, (3, 3, 3), method="grid")) == ref
            x = SparseTensor(feats, cs, KernelMapCache())
            outs.append(conv3d(x, w, 3).feats)
    outs[1].sum().backward()
    assert w.grad is not None
    torch.testing.assert_close(outs[0], outs[1].detach())
    torch.testing.assert_close(outs[0], outs[2])


def test_large_table_int32_grid():
    """From 32,767 table voxels the grid holds int32 positions; same pairs as the search."""
    cs = random_set(60000, 2, 1, extent=20, seed=7)
    assert len(cs) >= 1 << 15
    nb = km_mod.grid_neighbours(cs, cs, [(1, 0, 0)], 1)
    assert nb is not None and nb.dtype == torch.int32
    small = random_set(300, 1, 1, extent=5, seed=8)
    assert km_mod.grid_neighbours(small, small, [(1, 0, 0)], 1).dtype == torch.int16
    grid = submanifold_map(cs, (3, 3, 3), method="grid")
    window = submanifold_map(cs, (3, 3, 3), method="window")
    assert pair_set(grid) == pair_set(window)
