"""Pure-PyTorch sparse-voxel convolution backend (CPU and CUDA, no compiled extension).

`SparseTensor` holds voxel coordinates (batch, x, y, z), features and a tensor stride;
`quantize` makes one from a batch of point clouds. Kernel maps are computed once per
coordinate set and kept in the tensor's `KernelMapCache`. See docs/sparse.md.
"""

from ualpr.sparse.functional import (
    conv3d,
    conv_transpose3d,
    gem_pool,
    global_avg_pool,
    global_max_pool,
    global_sum_pool,
)
from ualpr.sparse.kernel_map import KernelMap, kernel_offsets
from ualpr.sparse.minkowski import kernel_from_minkowski, kernel_to_minkowski
from ualpr.sparse.nn import (
    GlobalAvgPool,
    GlobalMaxPool,
    SparseBatchNorm,
    SparseConv3d,
    SparseConvTranspose3d,
    SparseDropout,
    SparseReLU,
)
from ualpr.sparse.tensor import CoordinateSet, KernelMapCache, SparseTensor, quantize

__all__ = [
    "CoordinateSet",
    "GlobalAvgPool",
    "GlobalMaxPool",
    "KernelMap",
    "KernelMapCache",
    "SparseBatchNorm",
    "SparseConv3d",
    "SparseConvTranspose3d",
    "SparseDropout",
    "SparseReLU",
    "SparseTensor",
    "conv3d",
    "conv_transpose3d",
    "gem_pool",
    "global_avg_pool",
    "global_max_pool",
    "global_sum_pool",
    "kernel_from_minkowski",
    "kernel_offsets",
    "kernel_to_minkowski",
    "quantize",
]
