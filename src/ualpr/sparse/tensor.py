"""Sparse voxel tensors: integer coordinates with a batch index, features, a tensor stride.

Coordinates are kept in units of the finest grid (as MinkowskiEngine does): a tensor at stride
``s`` has x, y, z that are multiples of ``s``. Each voxel is also encoded as one int64 key
(batch in the top bits, then x, y, z with an offset), so neighbour search is a ``searchsorted``
in a sorted key array. Tensors made by this package keep their voxels sorted by key, so
per-cloud voxels are contiguous and neighbour queries arrive in sorted order (cache friendly).

Kernel maps depend only on coordinates, so they are computed once per coordinate set and
reused by every layer; they live in a `KernelMapCache` carried by the tensor (no global state).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

#: Bits per spatial axis in a key; coordinates must satisfy |c| < COORD_LIMIT.
AXIS_BITS = 16
_SHIFT = 1 << (AXIS_BITS - 1)
#: Margin kept free so that adding kernel offsets to a key never carries into another field.
_MARGIN = 1024
COORD_LIMIT = _SHIFT - _MARGIN
MAX_BATCH = 1 << (63 - 3 * AXIS_BITS)
X_UNIT = 1 << (2 * AXIS_BITS)
Y_UNIT = 1 << AXIS_BITS
SENTINEL_KEY = torch.iinfo(torch.int64).max


def encode_keys(coords: Tensor, check: bool = True) -> Tensor:
    """Pack (N, 4) integer coordinates (batch, x, y, z) into one int64 key per voxel.

    ``check=False`` skips the range check (two reductions and a device sync) for coordinates
    derived from checked ones, e.g. strided outputs.
    """
    c = coords.to(torch.int64)
    if check and c.numel():
        if int(c[:, 1:].abs().max()) >= COORD_LIMIT:
            raise ValueError(f"voxel coordinates must lie within +-{COORD_LIMIT}")
        if int(c[:, 0].min()) < 0 or int(c[:, 0].max()) >= MAX_BATCH:
            raise ValueError(f"batch indices must lie in [0, {MAX_BATCH})")
    return (
        (c[:, 0] << (3 * AXIS_BITS))
        | ((c[:, 1] + _SHIFT) << (2 * AXIS_BITS))
        | ((c[:, 2] + _SHIFT) << AXIS_BITS)
        | (c[:, 3] + _SHIFT)
    )


def decode_keys(keys: Tensor) -> Tensor:
    """Inverse of `encode_keys`: (N,) int64 keys -> (N, 4) int64 coordinates."""
    mask = (1 << AXIS_BITS) - 1
    return torch.stack(
        [
            keys >> (3 * AXIS_BITS),
            ((keys >> (2 * AXIS_BITS)) & mask) - _SHIFT,
            ((keys >> AXIS_BITS) & mask) - _SHIFT,
            (keys & mask) - _SHIFT,
        ],
        dim=1,
    )


def offset_key(dx: int, dy: int, dz: int) -> int:
    """The amount to add to a key to move it by (dx, dy, dz) voxels."""
    return dx * X_UNIT + dy * Y_UNIT + dz


class CoordinateSet:
    """One set of voxel coordinates at one stride, with its sorted keys for lookups.

    ``sorted_keys`` is the key array in ascending order and ``perm`` maps a position in it to
    the row of the voxel in the tensor (None when the rows are already sorted, the usual case).
    """

    def __init__(
        self, coords: Tensor, stride: int, batch_size: int, uid: int, keys: Tensor | None = None
    ) -> None:
        self.stride = int(stride)
        self.batch_size = int(batch_size)
        self.uid = uid
        #: (uid of the finer set, output row of each of its voxels) for strided outputs
        self.parents: tuple[int, Tensor] | None = None
        if keys is not None:  # trusted: made by this package, sorted, unique, on the lattice
            self.coords, self.keys, self.sorted_keys, self.perm = coords, keys, keys, None
            return
        if coords.ndim != 2 or coords.shape[1] != 4:
            raise ValueError(
                f"coordinates must be (N, 4) = (batch, x, y, z), got {tuple(coords.shape)}"
            )
        if coords.dtype not in (torch.int32, torch.int64):
            raise TypeError(f"coordinates must be int32 or int64, got {coords.dtype}")
        self.coords = coords.to(torch.int64)
        keys = encode_keys(self.coords)
        self.keys = keys
        if keys.numel() > 1 and not bool((keys[1:] > keys[:-1]).all()):
            sorted_keys, perm = torch.sort(keys)
            if bool((sorted_keys[1:] == sorted_keys[:-1]).any()):
                raise ValueError("duplicate voxel coordinates")
            self.sorted_keys, self.perm = sorted_keys, perm
        else:
            self.sorted_keys, self.perm = keys, None
        if self.coords.numel() and bool((self.coords[:, 1:] % self.stride != 0).any()):
            raise ValueError(
                f"coordinates of a stride-{stride} tensor must be multiples of {stride}"
            )

    def __len__(self) -> int:
        return self.coords.shape[0]


class KernelMapCache:
    """Coordinate sets and kernel maps shared by all tensors derived from one quantisation.

    ``enabled=False`` rebuilds every kernel map when asked (the naive baseline of the
    benchmark); coordinate sets are still kept, since transposed convolutions need them.
    """

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self._sets: list[CoordinateSet] = []
        self._by_stride: dict[int, CoordinateSet] = {}
        self._maps: dict[tuple[Any, ...], Any] = {}
        self._derived: dict[tuple[Any, ...], CoordinateSet] = {}

    def add(
        self, coords: Tensor, stride: int, batch_size: int, keys: Tensor | None = None
    ) -> CoordinateSet:
        """Register a coordinate set; the first set of each stride is the default for that stride.

        `keys` (sorted, unique) may be passed by callers that already have them.
        """
        cs = CoordinateSet(coords, stride, batch_size, uid=len(self._sets), keys=keys)
        self._sets.append(cs)
        self._by_stride.setdefault(cs.stride, cs)
        return cs

    def at_stride(self, stride: int) -> CoordinateSet:
        """The coordinate set registered first at `stride` (the target of transposed convs)."""
        try:
            return self._by_stride[stride]
        except KeyError:
            raise KeyError(f"no coordinates at stride {stride} in this cache "
                           f"(known: {sorted(self._by_stride)})") from None

    def derived(
        self, key: tuple[Any, ...], build: Callable[[], tuple[Any, ...]],
        source: CoordinateSet | None = None,
    ) -> CoordinateSet:
        """A coordinate set computed from another (e.g. a strided output); always cached.

        `build` returns (coords, sorted unique keys, stride, batch_size), optionally followed by
        the row in the new set of every voxel of `source` (kept as ``parents``).
        """
        cs = self._derived.get(key)
        if cs is None:
            coords, keys, stride, batch_size, *rest = build()
            cs = self.add(coords, stride, batch_size, keys=keys)
            if rest and source is not None:
                cs.parents = (source.uid, rest[0])
            self._derived[key] = cs
        return cs

    def kernel_map(self, key: tuple[Any, ...], build: Callable[[], Any]) -> Any:
        """The kernel map stored under `key`, built on first use (or every time when disabled)."""
        if not self.enabled:
            return build()
        km = self._maps.get(key)
        if km is None:
            km = build()
            self._maps[key] = km
        return km

    def __len__(self) -> int:
        return len(self._maps)


@dataclass
class SparseTensor:
    """Features (N, C) on voxels (N, 4) = (batch, x, y, z) at a tensor stride.

    ``coords`` are in units of the finest grid, multiples of ``stride``. ``cache`` holds the
    coordinate sets and kernel maps; tensors sharing coordinates share it.
    """

    feats: Tensor
    cset: CoordinateSet
    cache: KernelMapCache = field(repr=False)

    @classmethod
    def from_coords(
        cls,
        coords: Tensor,
        feats: Tensor,
        stride: int = 1,
        batch_size: int | None = None,
        cache: KernelMapCache | None = None,
    ) -> SparseTensor:
        """Build a tensor from user coordinates (any order, no duplicates) and features."""
        if feats.ndim != 2 or feats.shape[0] != coords.shape[0]:
            raise ValueError(
                f"features must be (N, C) with N = {coords.shape[0]}, got {tuple(feats.shape)}"
            )
        coords = coords.to(feats.device)
        if batch_size is None:
            batch_size = int(coords[:, 0].max()) + 1 if coords.numel() else 0
        cache = cache if cache is not None else KernelMapCache()
        return cls(feats, cache.add(coords, stride, batch_size), cache)

    @property
    def coords(self) -> Tensor:
        """(N, 4) int64 coordinates (batch, x, y, z)."""
        return self.cset.coords

    @property
    def stride(self) -> int:
        return self.cset.stride

    @property
    def batch_size(self) -> int:
        return self.cset.batch_size

    @property
    def F(self) -> Tensor:  # noqa: N802 - MinkowskiEngine's name, familiar to users
        return self.feats

    @property
    def C(self) -> Tensor:  # noqa: N802
        return self.cset.coords

    def __len__(self) -> int:
        return self.feats.shape[0]

    def replace(self, feats: Tensor) -> SparseTensor:
        """The same voxels with new features (what every point-wise op returns)."""
        if feats.shape[0] != self.feats.shape[0]:
            raise ValueError("new features must keep the number of voxels")
        return SparseTensor(feats, self.cset, self.cache)

    def __add__(self, other: SparseTensor) -> SparseTensor:
        if other.cset is not self.cset:
            raise ValueError("can only add sparse tensors on the same coordinate set")
        return self.replace(self.feats + other.feats)

    def batch_index(self) -> Tensor:
        """(N,) int64 cloud index of every voxel."""
        return self.cset.coords[:, 0]


def quantize(
    clouds: Tensor | Sequence[Tensor],
    step: float,
    cache: KernelMapCache | None = None,
    dtype: torch.dtype | None = None,
) -> SparseTensor:
    """Voxelise a batch of clouds (B, P, 3) or a list of (P_i, 3): unique voxels, feature 1 each.

    A voxel is ``floor(point / step)`` (MinkowskiEngine's ``sparse_quantize``); duplicates within
    a cloud collapse to one voxel, as MinkLoc3D's input has one feature (1.0) per occupied voxel.
    """
    if isinstance(clouds, Tensor):
        if clouds.ndim != 3 or clouds.shape[2] != 3:
            raise ValueError(f"clouds must be (B, P, 3), got {tuple(clouds.shape)}")
        b, p, _ = clouds.shape
        device = clouds.device
        vox = torch.floor(clouds.reshape(-1, 3) / step).to(torch.int64)
        batch = torch.arange(b, device=device).repeat_interleave(p)
        fdtype = dtype or (clouds.dtype if clouds.is_floating_point() else torch.float32)
    else:
        if not clouds:
            raise ValueError("no clouds to quantize")
        b = len(clouds)
        device = clouds[0].device
        vox = torch.floor(torch.cat([c.reshape(-1, 3) for c in clouds]) / step).to(torch.int64)
        batch = torch.cat([torch.full((c.shape[0],), i, device=device, dtype=torch.int64)
                           for i, c in enumerate(clouds)])
        fdtype = dtype or clouds[0].dtype
    keys = torch.unique(encode_keys(torch.cat([batch[:, None], vox], dim=1)))
    coords = decode_keys(keys)
    feats = torch.ones(coords.shape[0], 1, device=device, dtype=fdtype)
    cache = cache if cache is not None else KernelMapCache()
    return SparseTensor(feats, cache.add(coords, 1, b, keys=keys), cache)
