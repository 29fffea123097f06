"""Descriptor files from any framework (`D.npz`): read and checked, never unpickled.

A descriptor file holds `paths` (relative paths as in the pickles), `descriptors` (M, N, L) or
(N, L) float and, for probabilistic methods, a `variance` of the same shape. What a variance
means is the method's business (`Method.descriptor_arrays`): STUN's mean variance or PPE's MLS.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ualpr.embeddings import Embeddings
from ualpr.errors import DataFormatError


def read_descriptor_file(path: Path) -> tuple[list[str], Embeddings]:
    """`paths` and `descriptors` (and `variance`) of a D.npz, validated, never unpickled; every
    array's size is checked from the archive's directory and header before it is read."""
    from ualpr.data.formats import read_npz

    arrays = read_npz(path, {"paths": "US", "descriptors": "f", "variance": "f"})
    held = arrays.pop("__files__").tolist()
    missing = [key for key in ("paths", "descriptors") if key not in arrays]
    if missing:
        raise DataFormatError(f"{path}: lacks array(s) {', '.join(missing)} "
                              f"(holds {', '.join(held) or 'nothing'})")
    names, desc = arrays["paths"], arrays["descriptors"]
    if names.ndim != 1:
        raise DataFormatError(f"{path}: 'paths' must be a 1-D string array, "
                              f"found {names.dtype} {names.shape}")
    file_paths = [p.decode("utf-8", "replace") if isinstance(p, bytes) else str(p)
                  for p in names.tolist()]
    if desc.ndim not in (2, 3):
        raise DataFormatError(f"{path}: 'descriptors' must be float (M, N, L) or (N, L), "
                              f"found {desc.dtype} {desc.shape}")
    desc = desc[None] if desc.ndim == 2 else desc
    if desc.shape[1] != len(file_paths):
        raise DataFormatError(f"{path}: {len(file_paths)} paths but {desc.shape[1]} descriptors")
    if desc.shape[0] == 0 or desc.shape[2] == 0:
        raise DataFormatError(f"{path}: 'descriptors' of shape {desc.shape} hold no values")
    _check_finite(path, "descriptors", desc, file_paths)
    variance = arrays.get("variance")
    if variance is not None:
        variance = variance[None] if variance.ndim == 2 else variance
        if variance.shape != desc.shape:
            raise DataFormatError(f"{path}: 'variance' must be float of the descriptors' shape "
                                  f"{desc.shape}, found {variance.dtype} {variance.shape}")
        _check_finite(path, "variance", variance, file_paths)
        if (variance < 0).any():
            raise DataFormatError(f"{path}: 'variance' holds negative values")
    seen: dict[str, int] = {}
    for p in file_paths:
        seen[p] = seen.get(p, 0) + 1
    dup = next((p for p, n in seen.items() if n > 1), None)
    if dup is not None:
        raise DataFormatError(f"{path}: path {dup!r} appears {seen[dup]} times")
    emb = Embeddings(torch.from_numpy(np.ascontiguousarray(desc, np.float32)),
                     None if variance is None
                     else torch.from_numpy(np.ascontiguousarray(variance, np.float32)))
    return file_paths, emb


def check_informative(path: Path, emb: Embeddings) -> None:
    """Refuse descriptors that cannot rank anything: when, in every member, all the set's
    descriptors are zero or point the same way (constant vectors, one descriptor repeated),
    every cosine similarity ties and R@1 / AuROC come out as meaningless 50%."""
    mean = emb.mean.double()
    for member in mean:
        norms = member.norm(dim=1)  # float64: no float32 descriptor over- or underflows it
        nonzero = member[norms > 0] / norms[norms > 0, None]
        if len(nonzero) and (nonzero @ nonzero[0]).abs().min() < 1 - 1e-9:
            return
    zero = bool((mean == 0).all())
    raise DataFormatError(
        f"{path}: the descriptors of all {mean.shape[1]} submaps of the set are "
        + ("zero" if zero else "parallel (constant or repeated)")
        + "; every cosine similarity would tie, so no metric would mean anything")


def _check_finite(path: Path, key: str, values: np.ndarray, file_paths: list[str]) -> None:
    bad = ~np.isfinite(values).all(axis=(0, 2))
    if bad.any():
        first = file_paths[int(np.flatnonzero(bad)[0])]
        raise DataFormatError(f"{path}: '{key}' hold NaN or inf for {int(bad.sum())} of "
                              f"{len(file_paths)} clouds, e.g. {first!r}")


def align_to_paths(path: Path, file_paths: list[str], emb: Embeddings,
                   wanted: list[str]) -> Embeddings:
    """The embeddings in the order of `wanted`; every wanted path must be in the file."""
    index = {p: i for i, p in enumerate(file_paths)}
    missing = [p for p in wanted if p not in index]
    if missing:
        raise DataFormatError(
            f"{path}: {len(missing)} of the set's {len(wanted)} submap paths have no descriptor "
            f"(the file holds {len(file_paths)} paths), e.g. {missing[0]!r}"
        )
    return emb.select([index[p] for p in wanted])
