"""Kernel maps: which input voxel feeds which output voxel through which kernel offset.

Offset ordering (ours): for a kernel (kx, ky, kz) the offset with per-axis indices (ix, iy, iz)
has number ``k = (ix * ky + iy) * kz + iz`` (z varies fastest, the C order of a dense
``conv3d`` weight ``w[:, :, ix, iy, iz]``). Index i on an axis of size n means a displacement of
``(i - (n - 1) // 2) * s`` for odd n (centred) and ``i * s`` for even n (MinkowskiEngine's
convention: a kernel-2 stride-2 convolution at output q reads q and q + s), with s the input
tensor stride. MinkowskiEngine numbers the same offsets with x fastest; see
`ualpr.sparse.minkowski`.

A map is stored as (input row, output row, offset) pairs grouped by offset, which is what the
gather - matmul - scatter kernels consume.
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

    Stored as pairs (in_rows[i], out_rows[i]) through offset ``k``, grouped by offset and, within
    an offset, sorted by output row. ``identity`` is the offset that maps every row to itself
    (the centre of a submanifold convolution), or -1; its pairs are not stored, kernels handle
    it with one dense matmul instead of a gather and a scatter.
    """

    def __init__(self, in_rows: Tensor, out_rows: Tensor, offsets: Tensor, n_in: int,
                 n_out: int, kernel_volume: int, identity: int = -1) -> None:
        self.n_in, self.n_out = n_in, n_out
        self.kernel_volume, self.identity = kernel_volume, identity
        if identity >= 0:
            keep = offsets != identity
            in_rows, out_rows, offsets = in_rows[keep], out_rows[keep], offsets[keep]
        order = torch.argsort(offsets * max(n_out, 1) + out_rows)
        self.in_rows = in_rows[order]
        self.out_rows = out_rows[order]
        self.offsets = offsets[order]
        counts = torch.bincount(self.offsets, minlength=kernel_volume).tolist()
        self.bounds: list[tuple[int, int, int]] = []
        s = 0
        for k, c in enumerate(counts):
            if c:
                self.bounds.append((k, s, s + c))
            s += c
        self._slots: dict[bool, Tensor] = {}

    def pairs(self, transpose: bool = False) -> tuple[Tensor, Tensor, list[tuple[int, int, int]]]:
        """(in_rows, out_rows, [(offset, start, end)]): pairs grouped by offset, identity left out.

        With ``transpose`` the roles of input and output swap (a transposed convolution).
        """
        if transpose:
            return self.out_rows, self.in_rows, self.bounds
        return self.in_rows, self.out_rows, self.bounds

    def slots(self, transpose: bool = False) -> Tensor:
        """Row of every pair in an (n_out * K)-row im2col matrix: out_row * K + offset."""
        got = self._slots.get(transpose)
        if got is None:
            out_rows = self.in_rows if transpose else self.out_rows
            got = out_rows * self.kernel_volume + self.offsets
            self._slots[transpose] = got
        return got

    @property
    def table(self) -> Tensor:
        """(n_out, K) input row read by each output row through each offset (-1: none)."""
        kv = self.kernel_volume
        flat = torch.full((self.n_out * kv,), -1, dtype=torch.int64, device=self.in_rows.device)
        flat[self.slots()] = self.in_rows
        if self.identity >= 0:
            r = torch.arange(self.n_out, device=flat.device)
            flat[r * kv + self.identity] = r
        return flat.view(self.n_out, kv)

    def num_pairs(self) -> int:
        """Number of (input, output, offset) correspondences, the identity included."""
        return self.in_rows.numel() + (self.n_out if self.identity >= 0 else 0)


def lookup_map(
    queries: CoordinateSet,
    table: CoordinateSet,
    kernel_size: Size3,
    step: int,
    identity: int = -1,
) -> KernelMap:
    """Kernel map from `table` voxels (inputs) to `queries` voxels (outputs).

    One ``searchsorted`` per (dx, dy) column finds the first key at or above the lowest z of
    the column's window; the window's voxels are then among the next kz keys (unique keys on a
    lattice of spacing `step`), so no per-offset search, and sentinel keys spare bounds checks.
    Empty windows (most of them on surfaces) are dropped before the kz candidates are expanded.
    """
    kx, ky, kz = kernel_size
    sx, sy, sz = offset_starts(kernel_size)
    dev = queries.keys.device
    qk = queries.keys
    m = qk.numel()
    col_off = torch.tensor(
        [offset_key((sx + ix) * step, (sy + iy) * step, sz * step)
         for ix in range(kx) for iy in range(ky)],
        dtype=torch.int64, device=dev,
    )
    skeys = table.sorted_keys
    padded = torch.cat([skeys, torch.full((kz,), SENTINEL_KEY, dtype=torch.int64, device=dev)])
    span = (kz - 1) * step
    base = col_off[:, None] + qk[None, :]  # (ncol, m): each column's queries stay sorted
    pos = torch.searchsorted(skeys, base)
    nonempty = padded[pos] - base <= span
    col, row = nonempty.nonzero(as_tuple=True)  # windows holding at least one voxel
    cand = pos[col, row][:, None] + torch.arange(kz, device=dev)  # (W, kz)
    diff = padded[cand] - base[col, row][:, None]
    valid = diff <= span
    if step > 1:
        valid &= diff % step == 0
    w, j = valid.nonzero(as_tuple=True)
    dz = diff[w, j]
    if step > 1:
        dz = torch.div(dz, step, rounding_mode="floor")
    in_pos = cand[w, j]
    in_rows = in_pos if table.perm is None else table.perm[in_pos]
    out_rows = row[w]  # queries are taken in row order
    return KernelMap(in_rows, out_rows, col[w] * kz + dz, len(table), m, kx * ky * kz, identity)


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
    rows = torch.arange(len(cs_in), device=c.device)
    if not bool(found.all()):
        rows, out_rows, k = rows[found], out_rows[found], k[found]
    return KernelMap(rows, out_rows, k, len(cs_in), len(cs_out), kvol)
