"""What produced a result: a hash of ualpr's own source code, and the machine it ran on.

`__version__` has not changed since the first commit, so it cannot tell a result of today's code
from one of last month's. Resumable steps and the descriptor cache key their outputs by this hash
instead: a re-run after any change to the package redoes the work rather than reusing numbers
that the new code might not produce.
"""

from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path

import ualpr


@lru_cache(maxsize=1)
def code_hash() -> str:
    """A 16-hex-digit hash of every `.py` file of the installed `ualpr` package. Computed once
    per process (the package does not change under a running process)."""
    return tree_hash(Path(ualpr.__file__).resolve().parent)


def tree_hash(root: Path) -> str:
    """A hash of the `.py` files under `root`: their relative paths and bytes, sorted."""
    h = hashlib.sha256()
    for path in sorted(Path(root).rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode())
        h.update(b"\0")
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()[:16]


def environment_info() -> dict:
    """What ran the benchmark: versions and the machine, for the provenance section."""
    import os
    import platform

    import numpy
    import torch

    return {
        "ualpr": ualpr.__version__,
        "code": code_hash(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "machine": machine_name(),
        "cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def machine_name(device: str | None = None) -> str:
    """A human name for the processor or GPU timed, for Table III's caption: the GPU of a
    `device` like "cuda:0", the processor for "cpu", and without one the first GPU if any."""
    import os
    import platform

    import torch

    if device is None and torch.cuda.is_available():
        device = "cuda:0"
    if device is not None and str(device).startswith("cuda") and torch.cuda.is_available():
        return torch.cuda.get_device_name(torch.device(device))
    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass

    return f"{name} ({os.cpu_count()} CPUs)"


