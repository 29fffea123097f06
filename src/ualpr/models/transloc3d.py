"""TransLoc3D on our sparse backend: adaptive receptive fields, an external transformer, NetVLAD.

TransLoc3D (Xu et al., 2021) has four parts, each here a module of its own:

* ``stem``: quantise the [-1, 1] cloud (default step 0.01, feature 1.0 per voxel), conv 1 -> 32
  kernel 5 + BN + ReLU, then per stage a kernel-2 stride-2 conv (+ BN + ReLU) and one residual
  block of two 3x3x3 convs (MinkLoc3D's `BasicBlock`); planes (32, 64) end at stride 4.
* ``arf``: the adaptive receptive field module, SK-style selective kernels: parallel sparse
  convolutions (default 3x3x3 at dilations 1, 2 and 3: receptive fields 3, 5 and 7 voxels at
  the cost of 27 offsets each) + BN + ReLU, fused by channel attention computed per cloud
  (global average pool of the summed branches -> FC -> ReLU -> FC per branch -> softmax over
  branches -> weighted sum). Each cloud picks its own receptive field per channel. The
  branches keep the stem's width (64); ``projection`` (1x1 conv + BN + ReLU) then widens to
  ``channels`` (256), which costs a quarter of branches that are 256 wide themselves.
* ``transformer``: post-norm layers of multi-head external attention (Guo et al., 2021) and a
  feed-forward net over the voxel features. Attention reads two learnable memories shared by
  the heads, M_k and M_v (bias-free linear layers), with double normalisation: a softmax over
  the voxels *of the same cloud* (a segment softmax on the batch index: clouds never attend to
  each other), then an L1 normalisation over the memory units. Cost is linear in the voxels.
* ``dropout``: the MC Dropout slot (`SparseDropout`, an `nn.Dropout`) on the voxel features
  between the transformer and the aggregation; p = 0 (the default) is the identity.
* ``aggregation``: NetVLAD with context gating (`ualpr.models.netvlad`) over each cloud's voxels
  -> (B, output_dim), default 256.

Every part works on voxels of many clouds at once and reduces per cloud only through the batch
index, so in eval mode a cloud's descriptor does not depend on the rest of the batch, and it
does not depend on the order of points or voxels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from ualpr.models.minkloc3d import BasicBlock
from ualpr.models.netvlad import NetVLAD
from ualpr.sparse import (
    KernelMap,
    KernelMapCache,
    SparseBatchNorm,
    SparseConv3d,
    SparseDropout,
    SparseReLU,
    SparseTensor,
    global_avg_pool,
    kernel_offsets,
    quantize,
)
from ualpr.sparse import functional as SF  # noqa: N812
from ualpr.sparse.kernel_map import as_size3
from ualpr.sparse.tensor import CoordinateSet, offset_key

#: Largest displacement (in finest-grid units) a dilated kernel offset may have: the key
#: encoding leaves a margin of 1024 per axis, so larger shifts could wrap into another field.
MAX_DISPLACEMENT = 1000


# --------------------------------------------------------------------------- per-cloud helpers
def segment_softmax(logits: Tensor, segments: Tensor, num_segments: int) -> Tensor:
    """Softmax of `logits` (N, ...) over the rows sharing a segment id (`segments` (N,) int64).

    The per-cloud softmax of attention over voxels: max-subtracted for stability, with the max
    and the sum taken per segment, so no value of one cloud enters another cloud's softmax.
    """
    shape = (num_segments, *logits.shape[1:])
    idx = segments.view(-1, *([1] * (logits.ndim - 1))).expand_as(logits)
    seg_max = logits.new_full(shape, float("-inf")).scatter_reduce(
        0, idx, logits, reduce="amax", include_self=True)
    e = torch.exp(logits - seg_max.index_select(0, segments).detach())
    seg_sum = logits.new_zeros(shape).index_add(0, segments, e)
    return e / seg_sum.index_select(0, segments)


def pad_segments(feats: Tensor, segments: Tensor, num_segments: int) -> tuple[Tensor, Tensor]:
    """Rows (N, C) grouped per segment into zeros (num_segments, N_max, C), with the row mask.

    Rows keep their relative order within a segment; any row order is accepted.
    """
    n = feats.shape[0]
    counts = torch.bincount(segments, minlength=num_segments)
    order = torch.argsort(segments, stable=True)
    starts = torch.cumsum(counts, 0) - counts
    sorted_seg = segments[order]
    slot = torch.arange(n, device=feats.device) - starts[sorted_seg]
    n_max = int(counts.max()) if n else 0
    out = feats.new_zeros(num_segments, n_max, feats.shape[1])
    out[sorted_seg, slot] = feats[order]
    mask = torch.zeros(num_segments, n_max, dtype=torch.bool, device=feats.device)
    mask[sorted_seg, slot] = True
    return out, mask


# --------------------------------------------------------------------------- dilated convolution
def dilated_submanifold_map(cs: CoordinateSet, kernel_size: tuple[int, int, int],
                            dilation: int) -> KernelMap:
    """Kernel map of a stride-1 (submanifold) convolution whose taps are `dilation` voxels apart.

    One ``searchsorted`` of all shifted keys in the sorted key array; the backend's window
    lookup assumes taps one lattice step apart, so dilated taps are looked up directly.
    """
    if any(k % 2 == 0 for k in kernel_size):
        raise ValueError(f"dilated kernels must have odd sizes, got {kernel_size}")
    step = cs.stride * dilation
    disp = kernel_offsets(kernel_size) * step
    if int(disp.abs().max()) > MAX_DISPLACEMENT:
        raise ValueError(f"kernel {kernel_size} at dilation {dilation} and stride {cs.stride} "
                         f"reaches beyond {MAX_DISPLACEMENT} voxels")
    dev = cs.keys.device
    shifts = torch.tensor([offset_key(int(dx), int(dy), int(dz)) for dx, dy, dz in disp.tolist()],
                          dtype=torch.int64, device=dev)
    kvol = len(shifts)
    n = len(cs)
    skeys = cs.sorted_keys
    query = (cs.keys[None, :] + shifts[:, None]).reshape(-1)  # (K * n)
    pos = torch.searchsorted(skeys, query).clamp(max=max(n - 1, 0))
    found = skeys[pos] == query if n else torch.zeros_like(query, dtype=torch.bool)
    flat = found.nonzero(as_tuple=True)[0]
    offsets = torch.div(flat, n, rounding_mode="floor")
    out_rows = flat - offsets * n
    in_pos = pos[flat]
    in_rows = in_pos if cs.perm is None else cs.perm[in_pos]
    identity = kvol // 2  # the centre tap: every voxel reads itself
    return KernelMap(in_rows, out_rows, offsets, n, n, kvol, identity)


class DilatedSparseConv3d(nn.Module):
    """Submanifold sparse convolution with dilated taps; dilation 1 is `SparseConv3d`'s map.

    ``weight`` is (K, C_in, C_out) in the backend's offset order; maps are cached in the
    tensor's `KernelMapCache` like every other convolution's.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3,
                 dilation: int = 1, bias: bool = False) -> None:
        super().__init__()
        if dilation < 1:
            raise ValueError(f"dilation must be >= 1, got {dilation}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size = as_size3(kernel_size)
        self.dilation = int(dilation)
        self.kernel_volume = math.prod(self.kernel_size)
        self.weight = nn.Parameter(torch.empty(self.kernel_volume, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        bound = 1.0 / math.sqrt(in_channels * self.kernel_volume)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def kernel_map(self, x: SparseTensor) -> KernelMap:
        """The (cached) map of this convolution on `x`'s voxels."""
        if self.dilation == 1:
            return SF.conv_map(x, self.kernel_size, (1, 1, 1))[0]
        cs = x.cset
        return x.cache.kernel_map(("dilated", cs.uid, self.kernel_size, self.dilation),
                                  lambda: dilated_submanifold_map(cs, self.kernel_size,
                                                                  self.dilation))

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = SF.apply_kernel_map(x.feats, self.weight, self.kernel_map(x))
        if self.bias is not None:
            out = out + self.bias
        return x.replace(out)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"dilation={self.dilation}, bias={self.bias is not None}")


# --------------------------------------------------------------------------- the four parts
class SparseStem(nn.Module):
    """conv0 (kernel 5) + BN + ReLU, then per stage: conv k2 s2 + BN + ReLU + residual block."""

    def __init__(self, in_channels: int = 1, planes: Sequence[int] = (32, 64),
                 conv0_kernel_size: int = 5) -> None:
        super().__init__()
        if not planes:
            raise ValueError("the stem needs at least one stage")
        self.planes = tuple(int(p) for p in planes)
        self.conv0_kernel_size = conv0_kernel_size
        inplanes = self.planes[0]
        self.conv0 = SparseConv3d(in_channels, inplanes, conv0_kernel_size)
        self.bn0 = SparseBatchNorm(inplanes)
        self.convs = nn.ModuleList()
        self.bn = nn.ModuleList()
        self.blocks = nn.ModuleList()
        for plane in self.planes:
            self.convs.append(SparseConv3d(inplanes, inplanes, 2, stride=2))
            self.bn.append(SparseBatchNorm(inplanes))
            self.blocks.append(BasicBlock(inplanes, plane))
            inplanes = plane
        self.relu = SparseReLU(inplace=True)

    @property
    def out_channels(self) -> int:
        return self.planes[-1]

    @property
    def out_stride(self) -> int:
        return 2 ** len(self.planes)

    def build_kernel_maps(self, x: SparseTensor) -> SparseTensor:
        """Compute the stem's kernel maps into ``x.cache``; returns an empty tensor on the
        output voxels (for the maps of the parts that follow)."""
        SF.conv_map(x, as_size3(self.conv0_kernel_size), (1, 1, 1))
        cur = x
        for _ in self.planes:
            _, cs = SF.conv_map(cur, (2, 2, 2), (2, 2, 2))
            cur = SparseTensor(cur.feats[:0].new_empty(len(cs), 0), cs, cur.cache)
            SF.conv_map(cur, (3, 3, 3), (1, 1, 1))
        return cur

    def forward(self, x: SparseTensor) -> SparseTensor:
        x = self.relu(self.bn0(self.conv0(x)))
        for conv, bn, block in zip(self.convs, self.bn, self.blocks):
            x = block(self.relu(bn(conv(x))))
        return x


class AdaptiveReceptiveField(nn.Module):
    """SK-style selective kernels: parallel dilated convs fused by per-cloud channel attention.

    ``branches`` are (kernel size, dilation) pairs. The attention weights of a cloud (B, n, C)
    sum to one over the n branches for every channel (`branch_weights`).
    """

    def __init__(self, in_channels: int, out_channels: int,
                 branches: Sequence[Sequence[int]] = ((3, 1), (3, 2), (3, 3)),
                 reduction: int = 4, min_hidden: int = 32) -> None:
        super().__init__()
        if len(branches) < 1:
            raise ValueError("the adaptive receptive field needs at least one branch")
        self.branch_specs = [(int(k), int(d)) for k, d in branches]
        self.out_channels = out_channels
        self.convs = nn.ModuleList([DilatedSparseConv3d(in_channels, out_channels, k, d)
                                    for k, d in self.branch_specs])
        self.norms = nn.ModuleList([SparseBatchNorm(out_channels) for _ in self.branch_specs])
        hidden = max(out_channels // reduction, min_hidden)
        self.squeeze = nn.Linear(out_channels, hidden)
        self.excite = nn.Linear(hidden, out_channels * len(self.branch_specs))

    def build_kernel_maps(self, x: SparseTensor) -> None:
        for conv in self.convs:
            conv.kernel_map(x)

    def branch_weights(self, pooled: Tensor) -> Tensor:
        """Attention (B, n_branches, C) from the pooled sum of the branches (B, C)."""
        z = F.relu(self.squeeze(pooled))
        logits = self.excite(z).view(pooled.shape[0], len(self.branch_specs), self.out_channels)
        return torch.softmax(logits, dim=1)

    def forward(self, x: SparseTensor) -> SparseTensor:
        outs = torch.stack([F.relu(norm(conv(x)).feats)
                            for conv, norm in zip(self.convs, self.norms)])  # (n, N, C)
        weights = self.branch_weights(global_avg_pool(x.replace(outs.sum(0))))  # (B, n, C)
        per_voxel = weights.index_select(0, x.batch_index())  # (N, n, C)
        return x.replace(torch.einsum("nbc,bnc->nc", per_voxel, outs))


class ExternalAttention(nn.Module):
    """Multi-head external attention over the voxels of each cloud, with double normalisation.

    Per head: logits = M_k(q) over `memory_units` learnable keys, softmax over the voxels of the
    same cloud, L1 over the memory units, out = M_v(attention). M_k and M_v are shared by the
    heads (as in the paper); the query projection has no bias, since a bias shifts the logits
    of a cloud's voxels equally and the softmax over voxels cancels it.
    """

    def __init__(self, dim: int, heads: int = 4, memory_units: int = 64,
                 eps: float = 1e-9) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"channels ({dim}) must be divisible by heads ({heads})")
        self.dim, self.heads, self.head_dim = dim, heads, dim // heads
        self.memory_units = memory_units
        self.eps = eps
        self.query = nn.Linear(dim, dim, bias=False)
        self.memory_key = nn.Linear(self.head_dim, memory_units, bias=False)  # M_k
        self.memory_value = nn.Linear(memory_units, self.head_dim, bias=False)  # M_v
        self.proj = nn.Linear(dim, dim)

    def attention(self, feats: Tensor, segments: Tensor, num_segments: int) -> Tensor:
        """Doubly normalised attention (N, heads, memory_units) of voxels (N, dim)."""
        n = feats.shape[0]
        q = self.query(feats).view(n, self.heads, self.head_dim)
        attn = segment_softmax(self.memory_key(q), segments, num_segments)
        return attn / (self.eps + attn.sum(dim=-1, keepdim=True))

    def forward(self, feats: Tensor, segments: Tensor, num_segments: int) -> Tensor:
        attn = self.attention(feats, segments, num_segments)
        out = self.memory_value(attn).reshape(feats.shape[0], self.dim)
        return self.proj(out)


class ExternalTransformerLayer(nn.Module):
    """x = LN(x + EA(x)); x = LN(x + FFN(x)) (post-norm: LayerNorm is per voxel, no batch)."""

    def __init__(self, dim: int, heads: int = 4, memory_units: int = 64,
                 ffn_ratio: int = 2) -> None:
        super().__init__()
        self.attn = ExternalAttention(dim, heads, memory_units)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, dim * ffn_ratio), nn.GELU(),
                                 nn.Linear(dim * ffn_ratio, dim))
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, feats: Tensor, segments: Tensor, num_segments: int) -> Tensor:
        feats = self.norm1(feats + self.attn(feats, segments, num_segments))
        return self.norm2(feats + self.ffn(feats))


class ExternalTransformer(nn.Module):
    """A stack of external-attention layers on a `SparseTensor`'s features."""

    def __init__(self, dim: int, layers: int = 2, heads: int = 4, memory_units: int = 64,
                 ffn_ratio: int = 2) -> None:
        super().__init__()
        self.layers = nn.ModuleList([ExternalTransformerLayer(dim, heads, memory_units, ffn_ratio)
                                     for _ in range(layers)])

    def forward(self, x: SparseTensor) -> SparseTensor:
        feats, segments = x.feats, x.batch_index()
        for layer in self.layers:
            feats = layer(feats, segments, x.batch_size)
        return x.replace(feats)


class SparseNetVLAD(NetVLAD):
    """NetVLAD (with context gating) over each cloud's voxels: SparseTensor -> (B, output_dim).

    The same parameters and arithmetic as `NetVLAD` on (B, N, D) features; clouds with fewer
    voxels are zero-padded with their soft assignments masked, so padding adds nothing and a
    cloud's descriptor does not depend on the other clouds of the batch (in eval mode).
    """

    def forward_segments(self, feats: Tensor, segments: Tensor, num_segments: int) -> Tensor:
        """Descriptors (num_segments, output_dim) of voxels (N, D) grouped by `segments`."""
        if feats.shape[1] != self.feature_size:
            raise ValueError(f"NetVLAD expects {self.feature_size}-d features, "
                             f"got {feats.shape[1]}")
        activation = feats @ self.cluster_weights  # (N, K)
        if self.add_batch_norm:
            activation = self.bn1(activation)
        else:
            activation = activation + self.cluster_biases
        activation = torch.softmax(activation, dim=-1)
        a_sum = activation.new_zeros(num_segments, self.cluster_size).index_add(
            0, segments, activation)
        a = a_sum[:, None, :] * self.cluster_weights2  # (B, D, K)
        x_pad, _ = pad_segments(feats, segments, num_segments)  # padded rows are zero
        act_pad, _ = pad_segments(activation, segments, num_segments)  # ... and so their weights
        vlad = (act_pad.transpose(1, 2) @ x_pad).transpose(1, 2) - a  # (B, D, K)
        vlad = F.normalize(vlad, p=2, dim=1)  # intra-normalisation
        vlad = F.normalize(vlad.reshape(num_segments, -1), p=2, dim=1)
        vlad = self.bn2(vlad @ self.hidden1_weights)
        if self.gating is not None:
            vlad = self.gating(vlad)
        return vlad

    def forward(self, x: SparseTensor) -> Tensor:  # type: ignore[override]
        return self.forward_segments(x.feats, x.batch_index(), x.batch_size)


# --------------------------------------------------------------------------- the network
class TransLoc3D(nn.Module):
    """TransLoc3D place recognition: clouds (B, P, 3) in [-1, 1] -> descriptors (B, output_dim).

    Defaults keep it CPU-tractable at the paper's quantisation: stem planes (32, 64) (stride 4),
    three ARF branches (3x3x3 at dilations 1/2/3, 64 wide), a 1x1 projection to 256 channels,
    2 external-attention layers of 4 heads and 64 memory units, NetVLAD with 64 clusters and
    gating, 256-d output. ``dropout``
    is the MC Dropout slot on the voxel features between the transformer and the aggregation.
    """

    def __init__(self, quantization_step: float = 0.01, planes: Sequence[int] = (32, 64),
                 channels: int = 256,
                 arf_branches: Sequence[Sequence[int]] = ((3, 1), (3, 2), (3, 3)),
                 arf_reduction: int = 4, layers: int = 2, heads: int = 4,
                 memory_units: int = 64, ffn_ratio: int = 2, clusters: int = 64,
                 output_dim: int = 256, gating: bool = True, dropout: float = 0.0,
                 conv0_kernel_size: int = 5) -> None:
        super().__init__()
        if quantization_step <= 0:
            raise ValueError("quantization_step must be positive")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout}")
        self.quantization_step = float(quantization_step)
        self.output_dim = output_dim
        self.stem = SparseStem(1, planes, conv0_kernel_size)
        width = self.stem.out_channels
        self.arf = AdaptiveReceptiveField(width, width, arf_branches, arf_reduction)
        self.projection = nn.Sequential(SparseConv3d(width, channels, 1),
                                        SparseBatchNorm(channels), SparseReLU(inplace=True))
        self.transformer = ExternalTransformer(channels, layers, heads, memory_units, ffn_ratio)
        self.dropout = SparseDropout(dropout)
        self.aggregation = SparseNetVLAD(channels, clusters, output_dim, gating=gating)
        self._init_weights()

    def _init_weights(self) -> None:
        """Kaiming normal (fan_out, ReLU) on sparse convolutions, BN weight 1 bias 0, as
        MinkLoc3D; linear layers keep PyTorch's default and NetVLAD its 1/sqrt(D) init."""
        for m in self.modules():
            if isinstance(m, SparseConv3d | DilatedSparseConv3d):
                fan_out = m.kernel_volume * m.out_channels
                nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / fan_out))
            elif isinstance(m, SparseBatchNorm):
                nn.init.ones_(m.bn.weight)
                nn.init.zeros_(m.bn.bias)

    def _dtype(self) -> torch.dtype:
        return self.stem.conv0.weight.dtype

    def prepare(self, clouds: Tensor) -> SparseTensor:
        """Quantise clouds and build all kernel maps, to share between several forward passes
        (ensemble members, MC Dropout passes) through `forward_prepared`."""
        x = quantize(clouds, self.quantization_step, cache=KernelMapCache(), dtype=self._dtype())
        self.arf.build_kernel_maps(self.stem.build_kernel_maps(x))
        return x

    def local_features(self, x: SparseTensor) -> SparseTensor:
        """Voxel features (N, channels) at the stem's stride, before dropout and aggregation."""
        return self.transformer(self.projection(self.arf(self.stem(x))))

    def forward_prepared(self, x: SparseTensor) -> Tensor:
        """Descriptors (B, output_dim) of a tensor made by `prepare` (it is not modified)."""
        return self.aggregation(self.dropout(self.local_features(x)))

    def forward(self, clouds: Tensor) -> Tensor:
        return self.forward_prepared(self.prepare(clouds))
