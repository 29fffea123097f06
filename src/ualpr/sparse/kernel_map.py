"""Kernel maps: which input voxel feeds which output voxel through which kernel offset.

Offset ordering (ours): for a kernel (kx, ky, kz) the offset with per-axis indices (ix, iy, iz)
has number ``k = (ix * ky + iy) * kz + iz`` (z varies fastest, the C order of a dense
``conv3d`` weight ``w[:, :, ix, iy, iz]``). Index i on an axis of size n means a displacement of
``(i - (n - 1) // 2) * s`` for odd n (centred) and ``i * s`` for even n (MinkowskiEngine's
convention: a kernel-2 stride-2 convolution at output q reads q and q + s), with s the input
tensor stride. MinkowskiEngine numbers the same offsets with x fastest; see
`ualpr.sparse.minkowski`.

A map is stored as a table (n_out, K) of input rows (-1 where no voxel) and, derived on first
use, as pairs grouped by offset, which is what the gather - matmul - scatter kernels consume.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ualpr.sparse.tensor import (
    SENTINEL_KEY,
    CoordinateSet,
    decode_keys,
    encode_keys,
    offset_key,
)

Size3 = tuple[int, int, int]


def as_size3(v: int | tuple[int, ...]) -> Size3:
    """Normalise an int or a 3-tuple of kernel sizes / strides."""
    if isinstance(v, int):
        return (v, v, v)
    if len(v) != 3:
        raise ValueError(f"expected an int or 3 values, got {v!r}")
    return (int(v[0]), int(v[1]), int(v[2]))


def offset_starts(kernel_size: Size3) -> Size3:
    """Per-axis displacement (in strides) of offset index 0."""
    return tuple(-((k - 1) // 2) if k % 2 else 0 for k in kernel_size)  # type: ignore[return-value]


def kernel_offsets(kernel_size: int | tuple[int, ...]) -> Tensor:
    """(K, 3) displacements, in units of the input stride, in our offset order."""
    ks = as_size3(kernel_size)
    st = offset_starts(ks)
    axes = [torch.arange(k) + s for k, s in zip(ks, st)]
    grid = torch.meshgrid(*axes, indexing="ij")
    return torch.stack([g.reshape(-1) for g in grid], dim=1)


class KernelMap:
    """Input/output voxel correspondences of one convolution between two coordinate sets.

    ``table[o, k]`` is the input row read by output row ``o`` through offset ``k`` (-1: none).
    ``identity`` is the offset that maps every row to itself (the centre of a submanifold
    convolution), or -1; kernels handle it with one dense matmul instead of a gather.
    """

    def __init__(self, table: Tensor, n_in: int, identity: int = -1) -> None:
        self.table = table
        self.n_out, self.kernel_volume = table.shape
        self.n_in = n_in
        self.identity = identity
        self._pairs: dict[bool, tuple[Tensor, Tensor, list[tuple[int, int, int]]]] = {}
        self._im2col: dict[bool, Tensor] = {}

    def pairs(self, transpose: bool = False) -> tuple[Tensor, Tensor, list[tuple[int, int, int]]]:
        """(in_rows, out_rows, [(offset, start, end)]): pairs grouped by offset, identity left out.

        With ``transpose`` the roles of input and output swap (a transposed convolution).
        """
        got = self._pairs.get(transpose)
        if got is not None:
            return got
        if False in self._pairs:
            in_rows, out_rows, bounds = self._pairs[False]
            got = (out_rows, in_rows, bounds)
        else:
            t = self.table.t()
            if self.identity >= 0:
                t = t.clone()
                t[self.identity] = -1
            mask = t >= 0
            k_idx, out_rows = mask.nonzero(as_tuple=True)
            in_rows = t[mask]
            counts = mask.sum(1).tolist()
            bounds, s = [], 0
            for k, c in enumerate(counts):
                if c:
                    bounds.append((k, s, s + c))
                s += c
            got = (in_rows, out_rows, bounds) if not transpose else (out_rows, in_rows, bounds)
            self._pairs[False] = (in_rows, out_rows, bounds)
        self._pairs[transpose] = got
        return got

    def im2col_table(self, transpose: bool = False) -> Tensor:
        """(n_out, K) input rows with the sentinel row n_in for missing neighbours."""
        got = self._im2col.get(transpose)
        if got is None:
            if not transpose:
                got = torch.where(self.table >= 0, self.table, self.n_in)
            else:
                in_rows, out_rows, bounds = self.pairs(False)
                k = torch.empty_like(in_rows)
                for o, s, e in bounds:
                    k[s:e] = o
                kv = self.kernel_volume
                flat = torch.full((self.n_in * kv,), self.n_out, dtype=torch.int64,
                                  device=self.table.device)
                flat[in_rows * kv + k] = out_rows
                if self.identity >= 0:
                    r = torch.arange(self.n_in, device=flat.device)
                    flat[r * kv + self.identity] = r
                got = flat.view(self.n_in, kv)
            self._im2col[transpose] = got
        return got

    def num_pairs(self) -> int:
        """Number of (input, output, offset) correspondences, the identity included."""
        return int((self.table >= 0).sum())


def lookup_map(
    queries: CoordinateSet,
    table: CoordinateSet,
    kernel_size: Size3,
    step: int,
    identity: int = -1,
) -> KernelMap:
    """Kernel map from `table` voxels (inputs) to `queries` voxels (outputs).

    One ``searchsorted`` per (dx, dy) column finds the first key at or above the lowest z of
    the column's window; the window's voxels are then the next kz keys (unique keys on a
    lattice of spacing `step`), so no per-offset search and no bounds checks (sentinel keys).
    """
    kx, ky, kz = kernel_size
    sx, sy, sz = offset_starts(kernel_size)
    dev = queries.keys.device
    qk = queries.keys
    m = qk.numel()
    kvol = kx * ky * kz
    col_off = torch.tensor(
        [offset_key((sx + ix) * step, (sy + iy) * step, sz * step)
         for ix in range(kx) for iy in range(ky)],
        dtype=torch.int64, device=dev,
    )
    skeys = table.sorted_keys
    padded = torch.cat([skeys, torch.full((kz,), SENTINEL_KEY, dtype=torch.int64, device=dev)])
    base = col_off[:, None] + qk[None, :]  # (ncol, m): each column's queries stay sorted
    pos = torch.searchsorted(skeys, base)
    pos = pos[..., None] + torch.arange(kz, device=dev)  # (ncol, m, kz) candidate positions
    diff = padded[pos] - base[..., None]
    span = (kz - 1) * step
    valid = diff <= span
    if step > 1:
        valid &= diff % step == 0
    cols = torch.arange(kx * ky, device=dev)[:, None, None] * kz
    rows = torch.arange(m, device=dev)[None, :, None] * kvol
    dz = torch.div(torch.where(valid, diff, 0), step, rounding_mode="floor")
    dest = torch.where(valid, rows + cols + dz, m * kvol)
    src = pos if table.perm is None else table.perm[pos.clamp(max=len(table) - 1)]
    flat = torch.full((m * kvol + 1,), -1, dtype=torch.int64, device=dev)
    flat.scatter_(0, dest.reshape(-1), src.reshape(-1))
    flat[-1] = -1
    return KernelMap(flat[:-1].view(m, kvol), len(table), identity)


def submanifold_map(cs: CoordinateSet, kernel_size: Size3) -> KernelMap:
    """Map of a stride-1 convolution: outputs on the input coordinates."""
    ident = -1
    if all(k % 2 for k in kernel_size):
        ident = (kernel_size[0] // 2 * kernel_size[1] + kernel_size[1] // 2) * kernel_size[2] \
            + kernel_size[2] // 2
    return lookup_map(cs, cs, kernel_size, cs.stride, ident)


def downsample_coords(cs: CoordinateSet, stride: Size3) -> tuple[Tensor, Tensor, int, int]:
    """Output coordinates of a strided convolution: floor(c / s_out) * s_out, unique, sorted."""
    if len(set(stride)) != 1:
        raise ValueError("only isotropic strides are supported")
    s_out = cs.stride * stride[0]
    c = cs.coords.clone()
    c[:, 1:] = torch.div(c[:, 1:], s_out, rounding_mode="floor") * s_out
    keys = torch.unique(encode_keys(c))
    return decode_keys(keys), keys, s_out, cs.batch_size


def downsample_map(cs_in: CoordinateSet, cs_out: CoordinateSet, kernel_size: Size3,
                   stride: Size3) -> KernelMap:
    """Map of a strided convolution from `cs_in` onto its strided coordinates `cs_out`.

    When kernel == stride every input voxel has exactly one parent, found by one sorted
    search instead of a window lookup.
    """
    if kernel_size != stride:
        return lookup_map(cs_out, cs_in, kernel_size, cs_in.stride)
    s_out = cs_out.stride
    c = cs_in.coords
    parent = c.clone()
    parent[:, 1:] = torch.div(c[:, 1:], s_out, rounding_mode="floor") * s_out
    pkeys = encode_keys(parent)
    pos = torch.searchsorted(cs_out.sorted_keys, pkeys)
    found = cs_out.sorted_keys[pos.clamp(max=len(cs_out) - 1)] == pkeys
    out_rows = pos if cs_out.perm is None else cs_out.perm[pos.clamp(max=len(cs_out) - 1)]
    d = torch.div(c[:, 1:] - parent[:, 1:], cs_in.stride, rounding_mode="floor")
    k = (d[:, 0] * kernel_size[1] + d[:, 1]) * kernel_size[2] + d[:, 2]
    kvol = kernel_size[0] * kernel_size[1] * kernel_size[2]
    m = len(cs_out)
    dest = torch.where(found, out_rows * kvol + k, m * kvol)
    flat = torch.full((m * kvol + 1,), -1, dtype=torch.int64, device=c.device)
    flat.scatter_(0, dest, torch.arange(len(cs_in), device=c.device))
    flat[-1] = -1
    return KernelMap(flat[:-1].view(m, kvol), len(cs_in))
