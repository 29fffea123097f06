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

import threading
from typing import Literal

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

    Stored as pairs (in_rows[i], out_rows[i]) through offset ``k``, grouped by ascending offset
    (within an offset sorted by output row when the voxels are stored in key order).
    ``identity`` is the offset that maps every row to itself (the centre of a submanifold
    convolution), or -1; its pairs are not stored, kernels handle it with one dense matmul
    instead of a gather and a scatter.
    """

    def __init__(self, in_rows: Tensor, out_rows: Tensor, offsets: Tensor, n_in: int,
                 n_out: int, kernel_volume: int, identity: int = -1) -> None:
        if identity >= 0:
            keep = offsets != identity
            in_rows, out_rows, offsets = in_rows[keep], out_rows[keep], offsets[keep]
        order = torch.argsort(offsets * max(n_out, 1) + out_rows)
        offsets = offsets[order]
        counts = torch.bincount(offsets, minlength=kernel_volume).tolist()
        self._setup(in_rows[order], out_rows[order], counts, n_in, n_out, identity)
        self._offsets: Tensor | None = offsets

    @classmethod
    def from_groups(cls, in_rows: Tensor, out_rows: Tensor, counts: list[int], n_in: int,
                    n_out: int, identity: int = -1) -> KernelMap:
        """A map from pairs already grouped by ascending offset, ``counts[k]`` of offset k
        (the identity's count 0: its pairs are implicit). No sort, unlike the constructor."""
        km = cls.__new__(cls)
        km._setup(in_rows, out_rows, counts, n_in, n_out, identity)
        km._offsets = None
        return km

    def _setup(self, in_rows: Tensor, out_rows: Tensor, counts: list[int], n_in: int, n_out: int,
               identity: int) -> None:
        self.n_in, self.n_out = n_in, n_out
        self.kernel_volume, self.identity = len(counts), identity
        self.in_rows, self.out_rows = in_rows, out_rows
        self.counts = counts
        self.bounds: list[tuple[int, int, int]] = []
        s = 0
        for k, c in enumerate(counts):
            if c:
                self.bounds.append((k, s, s + c))
            s += c
        self._slots: dict[bool, Tensor] = {}

    @property
    def offsets(self) -> Tensor:
        """(P,) offset of every stored pair (made on first use for maps built from groups)."""
        if self._offsets is None:
            dev = self.in_rows.device
            self._offsets = torch.repeat_interleave(
                torch.arange(self.kernel_volume, device=dev),
                torch.tensor(self.counts, dtype=torch.int64, device=dev),
                output_size=self.in_rows.numel())
        return self._offsets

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


#: A dense lookup grid may have at most this many cells per lookup (query x offset) ...
GRID_CELLS_PER_LOOKUP = 32
#: ... and at most this many cells (int32) at once; a batch is looked up in chunks of clouds.
GRID_MAX_CELLS = 1 << 22
#: Grids this small are always fine, however few the lookups.
GRID_MIN_CELLS = 1 << 16
_FAR = 1 << 40  # per-cloud box of a cloud without voxels: [_FAR, -_FAR]

Method = Literal["auto", "grid", "window"]


def _sorted_coords(cs: CoordinateSet) -> Tensor:
    """(N, 4) coordinates in key order (the rows themselves for tensors made by the package)."""
    return cs.coords if cs.perm is None else cs.coords.index_select(0, cs.perm)


def _cloud_boxes(c: Tensor, batch_size: int) -> tuple[Tensor, Tensor]:
    """(B, 3) per-cloud min and max of coordinates (N, 4); a cloud without voxels gets
    min = +_FAR, max = -_FAR."""
    if batch_size == 1 and c.numel():
        return c[:, 1:].amin(0, keepdim=True), c[:, 1:].amax(0, keepdim=True)
    lo = c.new_full((batch_size, 3), _FAR)
    hi = c.new_full((batch_size, 3), -_FAR)
    idx = c[:, :1].expand(-1, 3)
    lo = lo.scatter_reduce(0, idx, c[:, 1:], reduce="amin")
    hi = hi.scatter_reduce(0, idx, c[:, 1:], reduce="amax")
    return lo, hi


class _Scratch(threading.local):
    """Zeroed int32 lookup grids kept between map builds, one per device and thread: a fresh
    grid of a few MB costs more in page faults than all its lookups. A grid is taken out while
    in use and put back zeroed, so an exception can lose one but never leave one dirty."""

    def __init__(self) -> None:
        self.grids: dict[tuple[torch.device, torch.dtype], Tensor] = {}


_SCRATCH = _Scratch()


def _take_grid(cells: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    grid = _SCRATCH.grids.pop((device, dtype), None)
    if grid is None or grid.numel() < cells:
        with torch.inference_mode(False):  # a normal tensor, usable in and out of inference mode
            grid = torch.zeros(cells, dtype=dtype, device=device)
    return grid


def release_scratch() -> None:
    """Free the lookup grids kept by this thread (at most GRID_MAX_CELLS int32 per device)."""
    _SCRATCH.grids.clear()


def grid_neighbours(queries: CoordinateSet, table: CoordinateSet, disp: list[tuple[int, int, int]],
                    step: int) -> Tensor | None:
    """(K', M) table: 1 + the position in `table`'s key order of the voxel at each query +
    displacement, 0 where there is none; queries in key order too; int16 below 32,767 table
    voxels, else int32. None when the grid would be too large (then use the sorted search).

    Each cloud gets a dense grid over its bounding box (of the table's voxels and of the
    queries' displaced windows, so no lookup needs a bounds check), on the lattice of `step`;
    a lookup is then one gather, where a sorted search costs log N dependent reads. Clouds
    share one grid extent and go in chunks of at most GRID_MAX_CELLS cells; the written cells
    are reset after use rather than the grid refilled. `disp` are displacements in finest-grid
    units, multiples of `step`, as are the coordinates of both sets.
    """
    kp, m, n = len(disp), len(queries), len(table)
    dev = queries.coords.device
    if kp == 0 or m == 0 or n == 0:
        return torch.zeros((kp, m), dtype=torch.int16, device=dev)
    nb = max(queries.batch_size, table.batch_size)
    qc, tc = _sorted_coords(queries), _sorted_coords(table)
    dmin = [min(d[a] for d in disp) for a in range(3)]
    dmax = [max(d[a] for d in disp) for a in range(3)]
    qlo, qhi = _cloud_boxes(qc, nb)
    tlo, thi = _cloud_boxes(tc, nb)
    lo = torch.minimum(tlo, qlo + torch.tensor(dmin, device=dev))
    hi = torch.maximum(thi, qhi + torch.tensor(dmax, device=dev))
    ext = torch.where(lo > hi, 1, torch.div(hi - lo, step, rounding_mode="floor") + 1)
    if nb == 1:
        ex = [ext.view(-1).tolist()]
        qcount, tcount = [m], [n]
    else:
        qn = torch.bincount(qc[:, 0], minlength=nb)
        tn = torch.bincount(tc[:, 0], minlength=nb)
        rows = torch.cat([ext, qn[:, None], tn[:, None]], dim=1).tolist()
        ex = [r[:3] for r in rows]
        qcount, tcount = [r[3] for r in rows], [r[4] for r in rows]
    e = [max(r[a] for r in ex) for a in range(3)]
    per_cloud = e[0] * e[1] * e[2]
    if per_cloud > GRID_MAX_CELLS:
        return None
    per_chunk = min(nb, GRID_MAX_CELLS // per_cloud)
    cells = per_chunk * per_cloud
    if cells > max(GRID_CELLS_PER_LOOKUP * kp * m, GRID_MIN_CELLS):
        return None
    sy, sx = e[2], e[1] * e[2]
    dl = torch.tensor([(dx * sx + dy * sy + dz) // step for dx, dy, dz in disp],
                      dtype=torch.int32, device=dev)

    def lin(c: Tensor) -> Tensor:  # grid cell of each voxel, clouds numbered within their chunk
        b = c[:, 0]
        g = c[:, 1:] - (lo if nb == 1 else lo.index_select(0, b))
        if step > 1:
            g = torch.div(g, step, rounding_mode="floor")
        cell = g[:, 0] * sx + g[:, 1] * sy + g[:, 2]
        if nb > 1:
            cell += (b if nb <= per_chunk else b.remainder(per_chunk)) * per_cloud
        return cell

    lq, lt = lin(qc).to(torch.int32), lin(tc)  # int32 halves the (K', M) index traffic
    # int16 entries when the positions fit (one cloud): half the grid's memory traffic
    dtype = torch.int16 if n < (1 << 15) - 1 else torch.int32
    grid = _take_grid(cells, dev, dtype)
    out = []
    q0 = t0 = 0
    for b0 in range(0, nb, per_chunk):
        q1 = q0 + sum(qcount[b0 : b0 + per_chunk])
        t1 = t0 + sum(tcount[b0 : b0 + per_chunk])
        cells_t = lt[t0:t1]
        grid.index_copy_(0, cells_t, torch.arange(t0 + 1, t1 + 1, dtype=dtype, device=dev))
        look = (dl[:, None] + lq[None, q0:q1]).view(-1)
        out.append(grid.index_select(0, look).view(kp, q1 - q0))
        grid.index_fill_(0, cells_t, 0)
        q0, t0 = q1, t1
    _SCRATCH.grids[(dev, dtype)] = grid
    return out[0] if len(out) == 1 else torch.cat(out, dim=1)


def _grouped_pairs(nb: Tensor) -> tuple[Tensor, Tensor, list[int]]:
    """(table position, query position, counts per row) of the hits of a (K', M) table of
    `grid_neighbours`, grouped by row (offset) and, within one, in query order."""
    kp, m = nb.shape
    flat = nb.view(-1).nonzero().squeeze(1)
    bounds = torch.arange(0, kp + 1, device=nb.device) * m
    counts = torch.diff(torch.searchsorted(flat, bounds)).tolist()
    q = flat.remainder(m) if m else flat
    t = nb.view(-1).index_select(0, flat).to(torch.int64) - 1
    return t, q, counts


def _to_rows(pos: Tensor, cs: CoordinateSet) -> Tensor:
    return pos if cs.perm is None else cs.perm.index_select(0, pos)


def _displacements(kernel_size: Size3, step: int, count: int | None = None) -> list[
        tuple[int, int, int]]:
    kx, ky, kz = kernel_size
    sx, sy, sz = offset_starts(kernel_size)
    disp = [((sx + ix) * step, (sy + iy) * step, (sz + iz) * step)
            for ix in range(kx) for iy in range(ky) for iz in range(kz)]
    return disp if count is None else disp[:count]


def lookup_map(
    queries: CoordinateSet,
    table: CoordinateSet,
    kernel_size: Size3,
    step: int,
    identity: int = -1,
    method: Method = "auto",
) -> KernelMap:
    """Kernel map from `table` voxels (inputs) to `queries` voxels (outputs).

    ``grid`` (dense lookup grid, `grid_neighbours`) is used by ``auto`` when its grid is small
    enough, else ``window`` (sorted search, `window_lookup_map`); both give the same pairs.
    """
    if method != "window":
        nb = grid_neighbours(queries, table, _displacements(kernel_size, step), step)
        if nb is not None:
            if identity >= 0:
                nb[identity] = 0
            t, q, counts = _grouped_pairs(nb)
            return KernelMap.from_groups(_to_rows(t, table), _to_rows(q, queries), counts,
                                         len(table), len(queries), identity)
        if method == "grid":
            raise ValueError("the dense lookup grid would be too large for these coordinates")
    return window_lookup_map(queries, table, kernel_size, step, identity)


def window_lookup_map(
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


def submanifold_map(cs: CoordinateSet, kernel_size: Size3, method: Method = "auto") -> KernelMap:
    """Map of a stride-1 convolution: outputs on the input coordinates.

    An odd kernel's map is symmetric: (i, o, k) is a pair iff (o, i, K - 1 - k) is (offset
    K - 1 - k is -offset k). So the grid looks up only the offsets before the centre and
    mirrors them, half the lookups, and the pairs come out grouped by offset with no sort.
    """
    ident = -1
    if all(k % 2 for k in kernel_size):
        ident = (kernel_size[0] // 2 * kernel_size[1] + kernel_size[1] // 2) * kernel_size[2] \
            + kernel_size[2] // 2
    if ident < 0 or method == "window":
        return lookup_map(cs, cs, kernel_size, cs.stride, ident, method)
    nb = grid_neighbours(cs, cs, _displacements(kernel_size, cs.stride, ident), cs.stride)
    if nb is None:
        if method == "grid":
            raise ValueError("the dense lookup grid would be too large for these coordinates")
        return window_lookup_map(cs, cs, kernel_size, cs.stride, ident)
    t, q, counts = _grouped_pairs(nb)
    # mirrored half: offset K - 1 - k holds the pairs of offset k with the roles swapped;
    # take the groups of the first half in reverse order (a gather, no sort)
    starts = [0] * ident
    for k in range(1, ident):
        starts[k] = starts[k - 1] + counts[k - 1]
    rev = counts[::-1]
    shift, u = [], 0
    for j, c in enumerate(rev):
        shift.append(starts[ident - 1 - j] - u)
        u += c
    dev = t.device
    total = t.numel()
    src = torch.arange(total, device=dev) + torch.repeat_interleave(
        torch.tensor(shift, dtype=torch.int64, device=dev),
        torch.tensor(rev, dtype=torch.int64, device=dev), output_size=total)
    in_pos = torch.cat([t, q.index_select(0, src)])
    out_pos = torch.cat([q, t.index_select(0, src)])
    n = len(cs)
    return KernelMap.from_groups(_to_rows(in_pos, cs), _to_rows(out_pos, cs),
                                 counts + [0] + rev, n, n, ident)


def downsample_coords(cs: CoordinateSet, stride: Size3) -> tuple[Tensor, Tensor, int, int,
                                                                 Tensor]:
    """Output coordinates of a strided convolution: floor(c / s_out) * s_out, unique, sorted;
    with the output row of every input voxel (its parent), which the map with kernel = stride
    reuses (`torch.unique` gives it with the same sort)."""
    if len(set(stride)) != 1:
        raise ValueError("only isotropic strides are supported")
    s_out = cs.stride * stride[0]
    c = cs.coords.clone()
    c[:, 1:] = torch.div(c[:, 1:], s_out, rounding_mode="floor") * s_out
    keys, parents = torch.unique(encode_keys(c, check=False), return_inverse=True)
    return decode_keys(keys), keys, s_out, cs.batch_size, parents


def downsample_map(cs_in: CoordinateSet, cs_out: CoordinateSet, kernel_size: Size3,
                   stride: Size3) -> KernelMap:
    """Map of a strided convolution from `cs_in` onto its strided coordinates `cs_out`.

    When kernel == stride every input voxel has exactly one parent: the row `downsample_coords`
    recorded, or one sorted search; pairs are grouped by offset with a one-hot mask (K x N), no
    sort.
    """
    if kernel_size != stride:
        return lookup_map(cs_out, cs_in, kernel_size, cs_in.stride)
    s_out = cs_out.stride
    c = cs_in.coords
    n = c.shape[0]
    found = None
    if cs_out.parents is not None and cs_out.parents[0] == cs_in.uid:
        out_rows = cs_out.parents[1]
    else:
        parent = c.clone()
        parent[:, 1:] = torch.div(c[:, 1:], s_out, rounding_mode="floor") * s_out
        pkeys = encode_keys(parent, check=False)
        last = max(len(cs_out) - 1, 0)
        pos = torch.searchsorted(cs_out.sorted_keys, pkeys).clamp(max=last)
        found = cs_out.sorted_keys[pos] == pkeys if len(cs_out) else pkeys < pkeys
        out_rows = pos if cs_out.perm is None else cs_out.perm[pos]
    d = torch.div(torch.remainder(c[:, 1:], s_out), cs_in.stride, rounding_mode="floor")
    k = (d[:, 0] * kernel_size[1] + d[:, 1]) * kernel_size[2] + d[:, 2]
    kvol = kernel_size[0] * kernel_size[1] * kernel_size[2]
    onehot = k[None, :] == torch.arange(kvol, device=c.device)[:, None]  # (K, N)
    if found is not None:
        onehot &= found[None, :]
    flat = onehot.view(-1).nonzero().squeeze(1)
    bounds = torch.arange(kvol + 1, device=c.device) * n
    counts = torch.diff(torch.searchsorted(flat, bounds)).tolist()
    rows = flat.remainder(n) if n else flat
    return KernelMap.from_groups(rows, out_rows.index_select(0, rows), counts, n, len(cs_out))
