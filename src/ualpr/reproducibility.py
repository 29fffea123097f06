"""Run-to-run reproducibility on CPU: what PyTorch's MKL needs before a run starts.

Two hazards, both in the MKL that PyTorch's x86 builds link:

* **Vector math resolves its kernels lazily, and racily** (pytorch/pytorch#188792). ATen hands
  contiguous float `log`, `exp`, `sqrt`, ... to MKL VML, one chunk per intra-op thread. The first
  call of each VML function picks its kernel; when that call runs on several threads at once,
  one thread can compute its whole chunk with a low-accuracy kernel. Here this hit GeM pooling's
  first `log` in a fresh process: half the batch's values off by up to 4e-5, a different
  gradient, a different network after training, in about one run in thirteen on two busy cores.
  Calling each function once on one element, before any parallel call, resolves the kernels.
* **MKL adjusts its thread count at run time** until `torch.set_num_threads` turns that off
  (MKL_DYNAMIC; Intel's conditions for reproducible results require it off). A weight gradient
  summed by one thread and by two differs in its last bits.

`prepare_cpu_math()` removes both; trainers and `Method.embed` call it before they compute.
"""

from __future__ import annotations

import torch

# The unary functions ATen may route to MKL VML (`aten/src/ATen/cpu/vml.h`); warming one that
# a build computes another way costs nothing.
_VECTOR_MATH = ("acos", "asin", "atan", "cos", "cosh", "sin", "sinh", "tan", "tanh", "erf",
                "erfc", "erfinv", "exp", "expm1", "log", "log10", "log1p", "log2", "sqrt",
                "rsqrt", "trunc", "lgamma", "sigmoid")


def warm_up_vector_math() -> None:
    """Call every VML-backed unary function once, on one element of each float dtype, on this
    thread: later calls from many threads then find their kernels chosen."""
    with torch.no_grad():
        for dtype in (torch.float32, torch.float64):
            x = torch.full((1,), 0.5, dtype=dtype)
            for name in _VECTOR_MATH:
                getattr(torch, name)(x)


def fix_thread_count(threads: int | None = None) -> int:
    """Use exactly `threads` intra-op threads (default: the current count) in every CPU kernel,
    MKL's included, for the rest of the process; returns the count."""
    n = torch.get_num_threads() if threads is None else int(threads)
    if n < 1:
        raise ValueError(f"threads must be >= 1, got {n}")
    torch.set_num_threads(n)
    return n


def prepare_cpu_math(threads: int | None = None) -> int:
    """Both of the above: cheap and idempotent, so every entry point can call it; returns the
    thread count."""
    n = fix_thread_count(threads)
    warm_up_vector_math()
    return n
