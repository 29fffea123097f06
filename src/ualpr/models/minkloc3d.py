"""MinkLoc3D on our sparse backend: a 3-D sparse FPN with GeM pooling (256-d descriptors).

Architecture (as in the public MinkLoc3D code, see shared/REFERENCE.md):

* quantise the [-1, 1] cloud at 0.01, feature 1.0 per occupied voxel;
* conv0 1 -> 32, kernel 5, batch norm, ReLU;
* three stages, each: conv kernel 2 stride 2 (+ BN + ReLU) and one residual block of two 3x3x3
  convs (basic, or MinkLoc3Dv2's ECA block); planes 32, 64, 64 (strides 2, 4, 8). Only the
  downsampling convs keep their channels; the first conv of a block changes them, with a 1x1
  conv + BN on the shortcut, as in MinkowskiEngine's ResNet `_make_layer`;
* FPN top-down: 1x1 conv 64 -> 256 on the stride-8 map, [dropout slot], transposed conv
  kernel 2 stride 2 onto the stride-4 voxels, plus a 1x1 conv 64 -> 256 lateral of the stride-4
  map (no BN or ReLU in the top-down pass);
* GeM pooling (learnable p, init 3) -> (B, 256).

Module and parameter names mirror MinkLoc3D's (``backbone.conv0``, ``backbone.bn0.bn``,
``backbone.convs.0``, ``backbone.blocks.0.0.conv1``, ``backbone.conv1x1.0``,
``backbone.tconvs.0``, ``pooling.p``), so `load_minkowski_state_dict` only renames ``kernel`` to
``weight`` and reorders kernel offsets.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Literal

import torch
from torch import Tensor, nn

from ualpr.models.layers import ECA, GeM
from ualpr.sparse import (
    KernelMapCache,
    SparseBatchNorm,
    SparseConv3d,
    SparseConvTranspose3d,
    SparseDropout,
    SparseReLU,
    SparseTensor,
    kernel_from_minkowski,
    quantize,
)
from ualpr.sparse import functional as SF  # noqa: N812
from ualpr.sparse.kernel_map import as_size3

BlockKind = Literal["basic", "eca"]


def _observed(*modules: nn.Module) -> bool:
    """Whether a call of these modules is watched: forward hooks, or a forward replaced on the
    instance (e.g. the MC Dropout pass sharing of `ualpr.methods.embedding`, which memoises
    module calls). Fast paths that would skip such a call are then not taken."""
    if getattr(nn.modules.module, "_global_forward_hooks", None) or getattr(
            nn.modules.module, "_global_forward_pre_hooks", None):
        return True
    return any("forward" in m.__dict__ or m._forward_hooks or m._forward_pre_hooks
               for m in modules)


def conv_bn(conv: SparseConv3d, bn: SparseBatchNorm, x: SparseTensor) -> SparseTensor:
    """bn(conv(x)); with the batch norm in eval mode (running statistics) it is folded into the
    convolution, weight * scale and bias = shift, the bias starting the output: one pass over
    the features less per layer, the same function. Not when the modules are `_observed`."""
    b = bn.bn
    if (b.training or b.running_var is None or b.running_mean is None or conv.bias is not None
            or _observed(conv, bn, b)):
        return bn(conv(x))
    scale = torch.rsqrt(b.running_var + b.eps)
    shift = -b.running_mean * scale
    if b.weight is not None:
        scale = scale * b.weight
        shift = shift * b.weight + b.bias
    return SF.conv3d(x, conv.weight * scale, conv.kernel_size, conv.stride, shift, conv.algorithm)


class BasicBlock(nn.Module):
    """Residual block: conv3-BN-ReLU-conv3-BN (+ ECA) + shortcut, ReLU (MinkowskiEngine ResNet)."""

    def __init__(self, inplanes: int, planes: int, eca: bool = False) -> None:
        super().__init__()
        self.conv1 = SparseConv3d(inplanes, planes, 3)
        self.norm1 = SparseBatchNorm(planes)
        self.conv2 = SparseConv3d(planes, planes, 3)
        self.norm2 = SparseBatchNorm(planes)
        self.relu = SparseReLU(inplace=True)
        self.eca = ECA(planes) if eca else None
        self.downsample = (
            nn.Sequential(SparseConv3d(inplanes, planes, 1), SparseBatchNorm(planes))
            if inplanes != planes else None
        )

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.relu(conv_bn(self.conv1, self.norm1, x))
        out = conv_bn(self.conv2, self.norm2, out)
        if self.eca is not None:
            out = self.eca(out)
        if self.downsample is None:
            residual = x
        else:
            residual = conv_bn(self.downsample[0], self.downsample[1], x)
        return self.relu(out + residual)


class MinkFPN(nn.Module):
    """Bottom-up sparse ResNet with one top-down FPN step; returns the stride-4 map (256 ch)."""

    def __init__(self, in_channels: int = 1, out_channels: int = 256,
                 planes: tuple[int, ...] = (32, 64, 64), conv0_kernel_size: int = 5,
                 dropout: float = 0.0, block: BlockKind = "basic",
                 fuse_top_down: bool = True) -> None:
        super().__init__()
        if len(planes) < 2:
            raise ValueError("MinkFPN needs at least two stages (the lateral is on stage -2)")
        if block not in ("basic", "eca"):
            raise ValueError(f"block must be 'basic' or 'eca', got {block!r}")
        self.planes = tuple(planes)
        self.conv0_kernel_size = conv0_kernel_size
        self.fuse_top_down = fuse_top_down
        inplanes = planes[0]
        self.conv0 = SparseConv3d(in_channels, inplanes, conv0_kernel_size)
        self.bn0 = SparseBatchNorm(inplanes)
        self.convs = nn.ModuleList()
        self.bn = nn.ModuleList()
        self.blocks = nn.ModuleList()
        for plane in planes:
            self.convs.append(SparseConv3d(inplanes, inplanes, 2, stride=2))
            self.bn.append(SparseBatchNorm(inplanes))
            self.blocks.append(nn.Sequential(BasicBlock(inplanes, plane, eca=block == "eca")))
            inplanes = plane
        self.conv1x1 = nn.ModuleList([SparseConv3d(planes[-1], out_channels, 1),
                                      SparseConv3d(planes[-2], out_channels, 1)])
        self.tconvs = nn.ModuleList([SparseConvTranspose3d(out_channels, out_channels, 2, 2)])
        self.dropout = SparseDropout(dropout)
        self.relu = SparseReLU(inplace=True)
        self._init_weights()

    def _init_weights(self) -> None:
        """MinkLoc3D's: Kaiming normal (fan_out, ReLU) on convolutions, BN weight 1 bias 0.
        The transposed conv keeps the default init, as in the public code (MinkowskiEngine's
        transposed convolution is not a `MinkowskiConvolution`)."""
        for m in self.modules():
            if isinstance(m, SparseConv3d):
                fan_out = m.kernel_volume * m.out_channels
                nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / fan_out))
            elif isinstance(m, SparseBatchNorm):
                nn.init.ones_(m.bn.weight)
                nn.init.zeros_(m.bn.bias)

    def build_kernel_maps(self, x: SparseTensor) -> None:
        """Compute every kernel map the forward pass will need, into ``x.cache``."""
        ks0 = as_size3(self.conv0_kernel_size)
        SF.conv_map(x, ks0, (1, 1, 1))
        cur = x
        for _ in self.planes:
            _, cs = SF.conv_map(cur, (2, 2, 2), (2, 2, 2))
            cur = SparseTensor(cur.feats[:0].new_empty(len(cs), 0), cs, cur.cache)
            SF.conv_map(cur, (3, 3, 3), (1, 1, 1))

    def forward(self, x: SparseTensor) -> SparseTensor:
        x = self.relu(conv_bn(self.conv0, self.bn0, x))
        lateral = None
        for i, (conv, bn, block) in enumerate(zip(self.convs, self.bn, self.blocks)):
            x = block(self.relu(conv_bn(conv, bn, x)))
            if i == len(self.convs) - 2:
                lateral = x
        assert lateral is not None
        top, tconv = self.conv1x1[0], self.tconvs[0]
        dropout_active = self.dropout.training and self.dropout.p > 0
        side = self.conv1x1[1]
        fast_side = side.bias is None and not _observed(side)
        if self.fuse_top_down and not dropout_active and top.bias is None:
            # 1x1 conv then transposed conv, both linear: one transposed conv with the product
            # of their weights (64 -> 256 per offset instead of 256 -> 256), same function.
            # (bmm of the expanded 1x1 weight: matmul would copy the 2 MB transposed-conv
            # weight into a transposed layout first, 3x slower)
            tw = tconv.weight
            w = torch.bmm(top.weight[0].expand(tw.shape[0], -1, -1), tw)
            # the 1x1 lateral starts the output, the transposed conv accumulates into it
            start = lateral.feats @ side.weight[0] if fast_side else None
            x = SF.conv_transpose3d(x, w, tconv.kernel_size, tconv.stride, target=lateral,
                                    bias=tconv.bias, algorithm=tconv.algorithm, start=start)
            if start is not None:
                return x
        else:
            x = tconv(self.dropout(top(x)), target=lateral)
        if x.cset is lateral.cset and fast_side:  # the 1x1 lateral added by one addmm
            return x.replace(torch.addmm(x.feats, lateral.feats, side.weight[0]))
        return x + side(lateral)


class MinkLoc3D(nn.Module):
    """MinkLoc3D place-recognition network: clouds (B, P, 3) in [-1, 1] -> descriptors (B, 256).

    ``dropout`` is the MC Dropout slot after the 1x1 conv on the stride-8 map (an `nn.Dropout`
    subclass). ``block="eca"`` gives MinkLoc3Dv2's ECA residual blocks. ``groups=M`` packs M
    independent members of 1/M the width into the network (`ualpr.models.packed`); the
    descriptor is their M descriptors side by side. ``cache_kernel_maps=False``
    rebuilds kernel maps in every layer (the naive baseline, for benchmarks only).
    """

    def __init__(self, quantization_step: float = 0.01, planes: tuple[int, ...] = (32, 64, 64),
                 output_dim: int = 256, dropout: float = 0.0, block: BlockKind = "basic",
                 conv0_kernel_size: int = 5, gem_p: float = 3.0, fuse_top_down: bool = True,
                 cache_kernel_maps: bool = True, groups: int = 1) -> None:
        super().__init__()
        if quantization_step <= 0:
            raise ValueError("quantization_step must be positive")
        if groups > 1 and block == "eca":
            raise ValueError("groups > 1 needs block='basic' (ECA mixes channels of all groups)")
        self.quantization_step = float(quantization_step)
        self.output_dim = output_dim
        self.cache_kernel_maps = cache_kernel_maps
        self.backbone = MinkFPN(1, output_dim, tuple(planes), conv0_kernel_size, dropout, block,
                                fuse_top_down)
        self.pooling = GeM(gem_p)
        # groups > 1: a packed ensemble of `groups` members 1/groups as wide (models/packed.py)
        self.descriptor_groups = groups
        if groups > 1:
            from ualpr.models.packed import pack

            pack(self.backbone, groups)

    def prepare(self, clouds: Tensor) -> SparseTensor:
        """Quantise clouds and build all kernel maps, to share between several forward passes
        (ensemble members, MC Dropout passes) through `forward_prepared`."""
        x = quantize(clouds, self.quantization_step,
                     cache=KernelMapCache(enabled=self.cache_kernel_maps),
                     dtype=self.pooling.p.dtype)
        if self.cache_kernel_maps:
            self.backbone.build_kernel_maps(x)
        return x

    def forward_prepared(self, x: SparseTensor) -> Tensor:
        """Descriptors (B, output_dim) of a tensor made by `prepare` (it is not modified)."""
        return self.pooling(self.backbone(x))

    def forward(self, clouds: Tensor) -> Tensor:
        return self.forward_prepared(self.prepare(clouds))


def load_minkowski_state_dict(model: MinkLoc3D, state_dict: Mapping[str, Tensor],
                              strict: bool = True) -> tuple[list[str], list[str]]:
    """Load a MinkLoc3D checkpoint trained with MinkowskiEngine into our `MinkLoc3D`.

    Assumed naming (that of the public MinkLoc3D code; verify with your checkpoint): convolution
    kernels ``<module>.kernel`` of shape (K, C_in, C_out) with x varying fastest over offsets
    (or (C_in, C_out) for kernel size 1), e.g. ``backbone.conv0.kernel``,
    ``backbone.convs.0.kernel``, ``backbone.blocks.1.0.downsample.0.kernel``,
    ``backbone.conv1x1.0.kernel``, ``backbone.tconvs.0.kernel``; batch norms
    ``<module>.bn.{weight,bias,running_mean,running_var,num_batches_tracked}`` (e.g.
    ``backbone.bn0.bn.weight``); GeM ``pooling.p``. A ``module.`` prefix (DataParallel) is
    dropped. Returns (missing, unexpected) keys as `nn.Module.load_state_dict` does.
    """
    convs = {name: m for name, m in model.named_modules()
             if isinstance(m, SparseConv3d | SparseConvTranspose3d)}
    mapped: dict[str, Tensor] = {}
    for key, value in state_dict.items():
        name = key[len("module."):] if key.startswith("module.") else key
        prefix, _, leaf = name.rpartition(".")
        if leaf == "kernel" and prefix in convs:
            conv = convs[prefix]
            mapped[prefix + ".weight"] = kernel_from_minkowski(value, conv.kernel_size)
        else:
            mapped[name] = value
    result = model.load_state_dict(mapped, strict=strict)
    return list(result.missing_keys), list(result.unexpected_keys)
