"""Reading and writing the benchmarks' pickles without ever running code from them.

Pickles are untrusted input: a normal `pickle.load` calls whatever the file names. `safe_load`
admits only plain containers, numbers, strings, numpy arrays and `TrainingTuple` records (from any
module, mapped onto our own type, so no module called `datasets` is imported); anything else is
refused with an error naming the file and the callable asked for, before anything runs.
"""

from __future__ import annotations

import io
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ualpr.errors import DataFormatError
from ualpr.fileio import write_bytes_atomic


@dataclass
class TrainingTuple:
    """One training submap, as in MinkLoc3D's `datasets.oxford.TrainingTuple`.

    `positives` (within 10 m) and `non_negatives` (within 50 m) are sorted indices into the same
    training dict; `position` is (northing, easting).
    """

    id: int
    timestamp: int
    rel_scan_filepath: str
    positives: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    non_negatives: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    position: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TrainingTuple):
            return NotImplemented
        return (
            self.id == other.id
            and self.timestamp == other.timestamp
            and self.rel_scan_filepath == other.rel_scan_filepath
            and np.array_equal(self.positives, other.positives)
            and np.array_equal(self.non_negatives, other.non_negatives)
            and np.allclose(self.position, other.position)
        )


_TRAINING_TUPLE_FIELDS = {
    "id", "timestamp", "rel_scan_filepath", "positives", "non_negatives", "position",
}


def _reconstruct_ndarray(subtype: Any, shape: Any, typecode: Any) -> np.ndarray:
    """Stand-in for numpy's `_reconstruct`, which would build any subclass it is handed."""
    if subtype is not np.ndarray:
        raise pickle.UnpicklingError(f"array subtype {subtype!r} is not numpy.ndarray")
    return np.ndarray.__new__(np.ndarray, shape, typecode)


def _safe_dtype(spec: Any, align: bool = False, copy: bool = False) -> np.dtype:
    dtype = np.dtype(spec, align=align, copy=copy)
    if dtype.hasobject:
        raise pickle.UnpicklingError("numpy arrays of Python objects are not admitted")
    return dtype


def _safe_scalar(dtype: np.dtype, data: bytes = b"") -> Any:
    if not isinstance(dtype, np.dtype) or dtype.hasobject:
        raise pickle.UnpicklingError("numpy scalars of Python objects are not admitted")
    return np.frombuffer(data, dtype=dtype, count=1)[0]


_NUMPY_MODULES = ("numpy.core.multiarray", "numpy._core.multiarray")
_ADMITTED: dict[tuple[str, str], Any] = {
    **{(m, "_reconstruct"): _reconstruct_ndarray for m in _NUMPY_MODULES},
    **{(m, "scalar"): _safe_scalar for m in _NUMPY_MODULES},
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): _safe_dtype,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("__builtin__", "set"): set,
    ("collections", "OrderedDict"): dict,
}


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if name == "TrainingTuple":
            return TrainingTuple
        try:
            return _ADMITTED[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(
                f"it asks for {module}.{name}, which is not plain data"
            ) from None


def _check_training_tuples(obj: Any) -> None:
    """A `TrainingTuple` built by BUILD from a dict must carry exactly the known fields."""
    if isinstance(obj, dict):
        for value in obj.values():
            if isinstance(value, TrainingTuple):
                missing = _TRAINING_TUPLE_FIELDS - set(vars(value))
                extra = set(vars(value)) - _TRAINING_TUPLE_FIELDS
                if missing or extra:
                    raise pickle.UnpicklingError(
                        f"TrainingTuple with fields {sorted(vars(value))}, expected "
                        f"{sorted(_TRAINING_TUPLE_FIELDS)}"
                    )


def safe_loads(data: bytes, source: str = "<bytes>") -> Any:
    """Unpickle `data`, admitting plain data only; `source` names the file in errors."""
    try:
        obj = _RestrictedUnpickler(io.BytesIO(data)).load()
        _check_training_tuples(obj)
        return obj
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError,
            IndexError, KeyError, MemoryError) as exc:
        raise DataFormatError(
            f"{source}: refused to unpickle: {exc} (only containers, numbers, strings, numpy "
            "arrays and TrainingTuple records are admitted)"
        ) from None


def safe_load(path: str | Path) -> Any:
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read: {exc.strerror}") from None
    return safe_loads(data, str(path))


class _CompatiblePickler(pickle._Pickler):  # the pure-Python pickler lets us name globals
    """Writes globals under the names the original tools import.

    `TrainingTuple` becomes `datasets.oxford.TrainingTuple` (MinkLoc3D's class) and numpy arrays use
    `numpy.core.multiarray._reconstruct`, which numpy 1.x and 2.x both resolve.
    """

    _RENAMES = {
        TrainingTuple: ("datasets.oxford", "TrainingTuple"),
    }

    def save_global(self, obj: Any, name: str | None = None) -> None:
        target = self._RENAMES.get(obj)
        if target is None and getattr(obj, "__name__", None) in ("_reconstruct", "scalar"):
            module = getattr(obj, "__module__", "")
            if module.startswith(("numpy._core", "numpy.core")):
                target = ("numpy.core.multiarray", obj.__name__)
        if target is None:
            super().save_global(obj, name)
            return
        module, qualname = target
        self.save(module)
        self.save(qualname)
        self.write(pickle.STACK_GLOBAL)
        self.memoize(obj)


def safe_dumps(obj: Any) -> bytes:
    buf = io.BytesIO()
    _CompatiblePickler(buf, protocol=4).dump(obj)
    return buf.getvalue()


def safe_dump(obj: Any, path: str | Path) -> None:
    """Pickle `obj` to `path` atomically, readable by the original tools."""
    write_bytes_atomic(path, safe_dumps(obj))
