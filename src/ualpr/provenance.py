"""What produced a result: a hash of ualpr's own source code.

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
