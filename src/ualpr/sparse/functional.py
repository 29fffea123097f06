"""Sparse convolutions and pooling as functions of `SparseTensor`s.

Two kernels compute a convolution from a `KernelMap`:

* ``pairs``: gather the input rows of all (input, output, offset) pairs with one
  ``index_select``, multiply each offset's block by its weight (one ``mm`` per offset, written
  into one buffer), scatter-add into the output with one ``index_add_``. Work is proportional to
  the number of real neighbours, the right choice for sparse surfaces and wide channels.
* ``im2col``: scatter the pairs' input rows into a zero (n_out, K * C_in) matrix and do one
  matmul. It wastes work on empty offsets but is fastest when K * C_in is small, e.g. the
  first convolution (C_in = 1, K = 125).

Both are autograd Functions with hand-written backward passes: autograd's backward of a
gather is a scatter that PyTorch would run per call; ours reuses the gathered gradient for the
weight and input gradients and never materialises index_put.

Weights are (K, C_in, C_out), K the kernel volume, in the offset order of `kernel_map`.
"""

from __future__ import annotations

import threading
from typing import Any, Literal

import torch
from torch import Tensor
from torch.autograd import Function

from ualpr.sparse.kernel_map import (
    KernelMap,
    Size3,
    as_size3,
    downsample_coords,
    downsample_map,
    lookup_map,
    submanifold_map,
)
from ualpr.sparse.tensor import CoordinateSet, SparseTensor

Algorithm = Literal["auto", "pairs", "im2col"]

#: `auto` uses im2col when K * C_in is at most this (the first layer of MinkLoc3D: 125 x 1).
IM2COL_MAX_COLUMNS = 160


class _Workspace(threading.local):
    """Gather / product buffers reused between convolutions on CPU, one set per thread.

    A convolution's gathered rows are a few MB per call (about 70 MB in a batch-16 training
    step); fresh buffers that size come from the OS each time, and their page faults cost more
    than the gather itself (2 ms of a 4 ms 64-channel layer). Nothing returned by a kernel
    aliases a buffer, and the backward passes gather again instead of saving the rows.
    """

    def __init__(self) -> None:
        self.bufs: dict[tuple[str, torch.dtype], Tensor] = {}


_WS = _Workspace()


def _buffer(slot: str, rows: int, cols: int, like: Tensor) -> Tensor:
    """An uninitialised (rows, cols) buffer of `like`'s dtype: the thread's reusable one on
    CPU, a fresh one elsewhere (CUDA's caching allocator already reuses memory)."""
    if like.device.type != "cpu":
        return like.new_empty(rows, cols)
    key, n = (slot, like.dtype), rows * cols
    buf = _WS.bufs.get(key)
    if buf is None or buf.numel() < n:
        with torch.inference_mode(False):  # a normal tensor, usable in and out of inference mode
            buf = torch.empty(max(n, 1 << 16), dtype=like.dtype)
        _WS.bufs[key] = buf
    return buf[:n].view(rows, cols)


def release_workspace() -> None:
    """Free this thread's convolution buffers (they grow to the largest layer seen)."""
    _WS.bufs.clear()


def _gather(slot: str, src: Tensor, rows: Tensor) -> Tensor:
    out = _buffer(slot, rows.numel(), src.shape[1], src)
    return torch.index_select(src, 0, rows, out=out)


def _start(feats: Tensor, weight: Tensor, bias: Tensor | None, ident: int, n_out: int,
           start: Tensor | None = None) -> Tensor:
    """The output before the gathered pairs are added: the identity offset's dense product and
    the bias (fused into one addmm), or the bias / zeros; all added into `start` when given."""
    c_out = weight.shape[2]
    if start is not None:
        if ident >= 0:
            start.addmm_(feats, weight[ident])
        if bias is not None:
            start.add_(bias)
        return start
    if ident >= 0:
        return feats @ weight[ident] if bias is None else torch.addmm(bias, feats, weight[ident])
    if bias is None:
        return feats.new_zeros(n_out, c_out)
    return bias.expand(n_out, c_out).clone()


def _pairs_forward(feats: Tensor, weight: Tensor, bias: Tensor | None, km: KernelMap,
                   transpose: bool, start: Tensor | None = None) -> Tensor:
    in_rows, out_rows, bounds = km.pairs(transpose)
    n_out = km.n_in if transpose else km.n_out
    out = _start(feats, weight, bias, km.identity, n_out, start)
    if bounds:
        xg = _gather("x", feats, in_rows)
        yg = _buffer("y", xg.shape[0], weight.shape[2], feats)
        for k, s, e in bounds:
            torch.mm(xg[s:e], weight[k], out=yg[s:e])
        out.index_add_(0, out_rows, yg)
    return out


class _PairConv(Function):
    @staticmethod
    def forward(ctx: Any, feats: Tensor, weight: Tensor, bias: Tensor | None,
                start: Tensor | None, km: KernelMap, transpose: bool) -> Tensor:
        feats = feats.contiguous()
        ctx.km, ctx.transpose = km, transpose
        ctx.save_for_backward(feats, weight)
        if start is not None:
            ctx.mark_dirty(start)
        return _pairs_forward(feats, weight, bias, km, transpose, start)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, Tensor, Tensor | None,
                                                  Tensor | None, None, None]:
        feats, weight = ctx.saved_tensors
        km = ctx.km
        in_rows, out_rows, bounds = km.pairs(ctx.transpose)
        grad = grad.contiguous()
        need_x = ctx.needs_input_grad[0]
        g_w = torch.zeros_like(weight)
        g_x = None
        if km.identity >= 0:
            torch.mm(feats.t(), grad, out=g_w[km.identity])
            if need_x:
                g_x = grad @ weight[km.identity].t()
        elif need_x:
            g_x = feats.new_zeros(feats.shape)
        if bounds:
            xg = _gather("x", feats, in_rows)  # gathered again: cheaper than keeping it
            gg = _gather("g", grad, out_rows)
            for k, s, e in bounds:
                torch.mm(xg[s:e].t(), gg[s:e], out=g_w[k])
            if need_x:
                buf = _buffer("y", gg.shape[0], feats.shape[1], feats)
                for k, s, e in bounds:
                    torch.mm(gg[s:e], weight[k].t(), out=buf[s:e])
                g_x.index_add_(0, in_rows, buf)
        g_b = grad.sum(0) if ctx.needs_input_grad[2] else None
        return g_x, g_w, g_b, grad if ctx.needs_input_grad[3] else None, None, None


def _im2col_forward(feats: Tensor, weight: Tensor, bias: Tensor | None, km: KernelMap,
                    transpose: bool, start: Tensor | None = None) -> Tensor:
    k, c_in, c_out = weight.shape
    col = _Im2colConv._col(feats, km, transpose, k)
    w2 = weight.reshape(k * c_in, c_out)
    if start is not None:
        start.addmm_(col, w2)
        return start if bias is None else start.add_(bias)
    return col @ w2 if bias is None else torch.addmm(bias, col, w2)


class _Im2colConv(Function):
    @staticmethod
    def _col(feats: Tensor, km: KernelMap, transpose: bool, k: int) -> Tensor:
        """The (n_out, K * C_in) im2col matrix: the pairs' input rows scattered into zeros."""
        c_in = feats.shape[1]
        in_rows, _, _ = km.pairs(transpose)
        n_out = km.n_in if transpose else km.n_out
        col = _buffer("col", n_out * k, c_in, feats).zero_()
        col.index_copy_(0, km.slots(transpose), _gather("x", feats, in_rows))
        col = col.view(n_out, k * c_in)
        if km.identity >= 0:
            col[:, km.identity * c_in : (km.identity + 1) * c_in] = feats
        return col

    @staticmethod
    def forward(ctx: Any, feats: Tensor, weight: Tensor, bias: Tensor | None,
                start: Tensor | None, km: KernelMap, transpose: bool) -> Tensor:
        feats = feats.contiguous()
        ctx.km, ctx.transpose = km, transpose
        ctx.save_for_backward(feats, weight)
        if start is not None:
            ctx.mark_dirty(start)
        return _im2col_forward(feats, weight, bias, km, transpose, start)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, Tensor, Tensor | None,
                                                  Tensor | None, None, None]:
        feats, weight = ctx.saved_tensors
        km = ctx.km
        k, c_in, c_out = weight.shape
        grad = grad.contiguous()
        col = _Im2colConv._col(feats, km, ctx.transpose, k)  # rebuilt: cheaper than keeping it
        g_w = (col.t() @ grad).view(k, c_in, c_out)
        g_x = None
        if ctx.needs_input_grad[0]:
            in_rows, _, _ = km.pairs(ctx.transpose)
            g_col = grad @ weight.reshape(k * c_in, c_out).t()  # (n_out, K * C_in)
            n_in = km.n_out if ctx.transpose else km.n_in
            if km.identity >= 0:
                g_x = g_col[:, km.identity * c_in : (km.identity + 1) * c_in].contiguous()
            else:
                g_x = grad.new_zeros(n_in, c_in)
            picked = g_col.view(-1, c_in).index_select(0, km.slots(ctx.transpose))
            g_x.index_add_(0, in_rows, picked)
        g_b = grad.sum(0) if ctx.needs_input_grad[2] else None
        return g_x, g_w, g_b, grad if ctx.needs_input_grad[3] else None, None, None


def apply_kernel_map(
    feats: Tensor,
    weight: Tensor,
    km: KernelMap,
    transpose: bool = False,
    algorithm: Algorithm = "auto",
    bias: Tensor | None = None,
    start: Tensor | None = None,
) -> Tensor:
    """out[o] = bias + sum over pairs (i, o, k) of feats[i] @ weight[k]; with `transpose`, i and
    o swap. The bias costs no pass of its own (it starts the output). With `start` (n_out,
    C_out) the result is accumulated into it in place and returned (autograd-aware): a sum
    with another layer's output without a zero-filled buffer and an extra addition."""
    if algorithm == "auto":
        algorithm = "im2col" if weight.shape[0] * weight.shape[1] <= IM2COL_MAX_COLUMNS else "pairs"
    if algorithm not in ("im2col", "pairs"):
        raise ValueError(f"unknown algorithm {algorithm!r}")
    if start is not None:
        n_out = km.n_in if transpose else km.n_out
        if start.shape != (n_out, weight.shape[2]):
            raise ValueError(f"start must be ({n_out}, {weight.shape[2]}), "
                             f"got {tuple(start.shape)}")
    fn = _Im2colConv if algorithm == "im2col" else _PairConv
    if torch.is_grad_enabled() and any(
            t is not None and t.requires_grad for t in (feats, weight, bias, start)):
        return fn.apply(feats, weight, bias, start, km, transpose)
    # nothing to differentiate: skip the autograd Function's bookkeeping (25 us a call)
    run = _im2col_forward if algorithm == "im2col" else _pairs_forward
    return run(feats.contiguous(), weight, bias, km, transpose, start)


def _check_weight(x: SparseTensor, weight: Tensor, kvol: int) -> None:
    if weight.ndim != 3 or weight.shape[0] != kvol or weight.shape[1] != x.feats.shape[1]:
        raise ValueError(
            f"weight must be (K={kvol}, C_in={x.feats.shape[1]}, C_out), got {tuple(weight.shape)}"
        )


def strided_coords(x: SparseTensor, stride: int | tuple[int, ...]) -> CoordinateSet:
    """The (cached) coordinate set of `x` downsampled by `stride` (floor(c / s) * s)."""
    st = as_size3(stride)
    return x.cache.derived(("down", x.cset.uid, st), lambda: downsample_coords(x.cset, st),
                           source=x.cset)


def conv_map(x: SparseTensor, kernel_size: Size3, stride: Size3) -> tuple[KernelMap, CoordinateSet]:
    """The (cached) kernel map and output coordinates of a convolution of `x`."""
    cs = x.cset
    if stride == (1, 1, 1):
        km = x.cache.kernel_map(("sub", cs.uid, kernel_size),
                                lambda: submanifold_map(cs, kernel_size))
        return km, cs
    out = strided_coords(x, stride)
    km = x.cache.kernel_map(("down", cs.uid, kernel_size, stride),
                            lambda: downsample_map(cs, out, kernel_size, stride))
    return km, out


def conv3d(
    x: SparseTensor,
    weight: Tensor,
    kernel_size: int | tuple[int, ...],
    stride: int | tuple[int, ...] = 1,
    bias: Tensor | None = None,
    algorithm: Algorithm = "auto",
) -> SparseTensor:
    """Sparse convolution. Stride 1: submanifold (outputs on the input voxels). Stride s: outputs
    on floor(c / (s * x.stride)) * (s * x.stride), MinkowskiEngine's strided coordinates."""
    ks, st = as_size3(kernel_size), as_size3(stride)
    kvol = ks[0] * ks[1] * ks[2]
    _check_weight(x, weight, kvol)
    if kvol == 1 and st == (1, 1, 1):
        out = x.feats @ weight[0] if bias is None else torch.addmm(bias, x.feats, weight[0])
        cs = x.cset
    else:
        km, cs = conv_map(x, ks, st)
        out = apply_kernel_map(x.feats, weight, km, False, algorithm, bias)
    return SparseTensor(out, cs, x.cache)


def transpose_map(x: SparseTensor, target: CoordinateSet, kernel_size: Size3,
                  stride: Size3) -> KernelMap:
    """The (cached) map of a strided convolution from `target` onto `x`'s voxels."""
    cache = x.cache
    derived = cache.derived(("down", target.uid, stride), lambda: downsample_coords(target, stride),
                            source=target)
    if derived is x.cset:  # x lives on the strided coordinates of target: reuse the forward map
        return cache.kernel_map(("down", target.uid, kernel_size, stride),
                                lambda: downsample_map(target, x.cset, kernel_size, stride))
    return cache.kernel_map(("pair", x.cset.uid, target.uid, kernel_size),
                            lambda: lookup_map(x.cset, target, kernel_size, target.stride))


def conv_transpose3d(
    x: SparseTensor,
    weight: Tensor,
    kernel_size: int | tuple[int, ...],
    stride: int | tuple[int, ...],
    target: SparseTensor | CoordinateSet | None = None,
    bias: Tensor | None = None,
    algorithm: Algorithm = "auto",
    start: Tensor | None = None,
) -> SparseTensor:
    """Transposed convolution onto finer coordinates: out[p] += x[q] @ weight[k] for every pair
    (p, q, k) of the strided convolution from the fine voxels p onto the coarse voxels q.

    `target` defaults to the first coordinate set of stride x.stride / stride in the cache (the
    tensor that was downsampled), as MinkowskiEngine does. `start`: features on the target's
    voxels the result is accumulated into, in place (see `apply_kernel_map`).
    """
    ks, st = as_size3(kernel_size), as_size3(stride)
    if len(set(st)) != 1 or x.stride % st[0]:
        raise ValueError(f"cannot upsample a stride-{x.stride} tensor by {stride}")
    if target is None:
        tcs = x.cache.at_stride(x.stride // st[0])
    else:
        tcs = target.cset if isinstance(target, SparseTensor) else target
        if tcs.stride * st[0] != x.stride:
            raise ValueError(f"target stride {tcs.stride} x {st[0]} != input stride {x.stride}")
    _check_weight(x, weight, ks[0] * ks[1] * ks[2])
    km = transpose_map(x, tcs, ks, st)
    out = apply_kernel_map(x.feats, weight, km, True, algorithm, bias, start)
    return SparseTensor(out, tcs, x.cache)


def global_sum_pool(x: SparseTensor) -> Tensor:
    """(B, C) sum of features per cloud (index_add_ over the batch index; a plain sum for one
    cloud, 3x faster)."""
    if x.batch_size == 1:
        return x.feats.sum(0, keepdim=True)
    out = x.feats.new_zeros(x.batch_size, x.feats.shape[1])
    return out.index_add(0, x.batch_index(), x.feats)


def voxel_counts(x: SparseTensor) -> Tensor:
    """(B,) number of voxels per cloud."""
    return torch.bincount(x.batch_index(), minlength=x.batch_size)


def global_avg_pool(x: SparseTensor) -> Tensor:
    """(B, C) mean of features per cloud; a cloud without voxels gives zeros."""
    n = voxel_counts(x).clamp(min=1).to(x.feats.dtype)
    return global_sum_pool(x) / n[:, None]


def global_max_pool(x: SparseTensor) -> Tensor:
    """(B, C) maximum of features per cloud."""
    idx = x.batch_index()[:, None].expand_as(x.feats)
    out = x.feats.new_full((x.batch_size, x.feats.shape[1]), float("-inf"))
    return out.scatter_reduce(0, idx, x.feats, reduce="amax", include_self=True)


class _ClampPow(Function):
    """clamp(x, eps) ** p with a scalar tensor p, via one log and one exp; autograd's pow with a
    tensor exponent costs several passes (and `where`s) over the large (N, C) map."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, p: Tensor, eps: float) -> Tensor:
        log_x = x.clamp(min=eps).log_()
        y = (log_x * p).exp_()
        ctx.save_for_backward(x, p, log_x, y)
        ctx.eps = eps
        return y

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, Tensor | None, None]:
        x, p, log_x, y = ctx.saved_tensors
        gy = grad * y
        g_p = (gy * log_x).sum().reshape(p.shape) if ctx.needs_input_grad[1] else None
        g_x = None
        if ctx.needs_input_grad[0]:  # d/dx x^p = p x^(p-1) = p y / x, zero where clamped
            g_x = gy.mul_(p).div_(x.clamp(min=ctx.eps)).mul_(x > ctx.eps)
        return g_x, g_p, None


def clamp_pow(x: Tensor, p: Tensor, eps: float = 1e-6) -> Tensor:
    """clamp(x, min=eps) ** p for a one-element tensor p (GeM's powering), fast backward.

    Without gradients it runs in place on one buffer (`pow` with a tensor exponent is 4x
    slower than log, mul, exp)."""
    if p.numel() != 1:
        return x.clamp(min=eps).pow(p)
    if not torch.is_grad_enabled() or not (x.requires_grad or p.requires_grad):
        return x.clamp(min=eps).log_().mul_(p).exp_()
    return _ClampPow.apply(x, p, eps)


def gem_pool(x: SparseTensor, p: Tensor, eps: float = 1e-6) -> Tensor:
    """Generalised-mean pooling per cloud: (mean of clamp(f, eps) ** p) ** (1 / p)."""
    powered = x.replace(clamp_pow(x.feats, p, eps))
    return global_avg_pool(powered).pow(1.0 / p)
