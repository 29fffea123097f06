"""`nn.Module` layers on `SparseTensor`s: convolutions, batch norm, activation, dropout, pooling."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F  # noqa: N812

from ualpr.sparse import functional as SF  # noqa: N812
from ualpr.sparse.kernel_map import as_size3
from ualpr.sparse.tensor import SparseTensor


class _ConvBase(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | tuple[int, ...],
                 stride: int | tuple[int, ...], bias: bool, algorithm: SF.Algorithm) -> None:
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride = as_size3(kernel_size), as_size3(stride)
        self.kernel_volume = math.prod(self.kernel_size)
        self.algorithm = algorithm
        self.weight = nn.Parameter(torch.empty(self.kernel_volume, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """MinkowskiEngine's default: uniform in +-1 / sqrt(fan), fan = C_in * K."""
        bound = 1.0 / math.sqrt(self.in_channels * self.kernel_volume)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"stride={self.stride}, bias={self.bias is not None}")


class SparseConv3d(_ConvBase):
    """Sparse convolution; stride 1 is submanifold, stride s outputs on strided coordinates.

    ``weight`` is (K, C_in, C_out) in the offset order documented in `ualpr.sparse.kernel_map`.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | tuple[int, ...],
                 stride: int | tuple[int, ...] = 1, bias: bool = False,
                 algorithm: SF.Algorithm = "auto") -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride, bias, algorithm)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return SF.conv3d(x, self.weight, self.kernel_size, self.stride, self.bias, self.algorithm)


class SparseConvTranspose3d(_ConvBase):
    """Transposed sparse convolution back onto finer coordinates (by default those that were
    downsampled to make the input)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | tuple[int, ...],
                 stride: int | tuple[int, ...], bias: bool = False,
                 algorithm: SF.Algorithm = "auto") -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride, bias, algorithm)

    def forward(self, x: SparseTensor, target: SparseTensor | None = None) -> SparseTensor:
        return SF.conv_transpose3d(x, self.weight, self.kernel_size, self.stride, target,
                                   self.bias, self.algorithm)


class SparseBatchNorm(nn.Module):
    """Batch norm over all voxels of the batch; ``.bn`` keeps MinkowskiEngine's parameter names."""

    def __init__(self, num_features: int, eps: float = 1e-5, momentum: float = 0.1) -> None:
        super().__init__()
        self.bn = nn.BatchNorm1d(num_features, eps=eps, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(self.bn(x.feats))


class SparseReLU(nn.Module):
    """ReLU on features."""

    def __init__(self, inplace: bool = False) -> None:
        super().__init__()
        self.inplace = inplace

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(F.relu(x.feats, inplace=self.inplace))


class SparseDropout(nn.Dropout):
    """Dropout on features. A subclass of `nn.Dropout`, so MC Dropout finds it with
    ``isinstance(m, nn.Dropout)`` and can switch only these modules to train mode."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(F.dropout(x.feats, self.p, self.training, self.inplace))


class GlobalAvgPool(nn.Module):
    """(B, C) mean of features per cloud."""

    def forward(self, x: SparseTensor) -> Tensor:
        return SF.global_avg_pool(x)


class GlobalMaxPool(nn.Module):
    """(B, C) max of features per cloud."""

    def forward(self, x: SparseTensor) -> Tensor:
        return SF.global_max_pool(x)
