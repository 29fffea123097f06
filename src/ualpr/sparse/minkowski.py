"""Converting kernels between MinkowskiEngine's layout and ours.

Both store a kernel as (K, C_in, C_out) over the same set of offsets; they differ in numbering.
MinkowskiEngine (0.5, hyper-cube region) lets x vary fastest: ``k_me = ix + kx * (iy + ky * iz)``;
we let z vary fastest: ``k = (ix * ky + iy) * kz + iz`` (see `ualpr.sparse.kernel_map`). The
displacement of an index is the same in both (centred for odd sizes, starting at 0 for even).
This is our reading of MinkowskiEngine's kernel region; check it on a checkpoint of your own.
"""

from __future__ import annotations

from torch import Tensor

from ualpr.sparse.kernel_map import as_size3


def kernel_from_minkowski(kernel: Tensor, kernel_size: int | tuple[int, ...]) -> Tensor:
    """(K, C_in, C_out) kernel in MinkowskiEngine's offset order -> ours. A 2-D (C_in, C_out)
    kernel (MinkowskiEngine's kernel-size-1 storage) becomes (1, C_in, C_out)."""
    kx, ky, kz = as_size3(kernel_size)
    if kernel.ndim == 2:
        kernel = kernel[None]
    if kernel.shape[0] != kx * ky * kz:
        raise ValueError(f"kernel has {kernel.shape[0]} offsets, kernel size {kernel_size} needs "
                         f"{kx * ky * kz}")
    c_in, c_out = kernel.shape[1:]
    return (kernel.reshape(kz, ky, kx, c_in, c_out).permute(2, 1, 0, 3, 4)
            .reshape(kx * ky * kz, c_in, c_out).contiguous())


def kernel_to_minkowski(weight: Tensor, kernel_size: int | tuple[int, ...]) -> Tensor:
    """Our (K, C_in, C_out) kernel -> MinkowskiEngine's offset order (the inverse)."""
    kx, ky, kz = as_size3(kernel_size)
    c_in, c_out = weight.shape[1:]
    return (weight.reshape(kx, ky, kz, c_in, c_out).permute(2, 1, 0, 3, 4)
            .reshape(kx * ky * kz, c_in, c_out).contiguous())
