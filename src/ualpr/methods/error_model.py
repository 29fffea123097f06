"""The error model of `standard+learned`: P(top-1 wrong | retrieval evidence), kept as JSON.

A logistic regression on standardised evidence (`ualpr.methods.evidence`), fitted by
scikit-learn. Its probabilities are calibrated by construction on the data it was fitted on
(the log loss is a proper scoring rule), and a linear model extrapolates to novel environments
more gently than trees. The fitted model is a handful of numbers, so it is saved as JSON
(`error_model.json`) and read back without scikit-learn and without pickle: loading a model
never runs code.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ualpr.errors import DataFormatError, UalprError
from ualpr.fileio import read_json, write_text_atomic

__all__ = ["ERROR_MODEL_JSON", "ErrorModel", "fit_error_model", "redundant_native"]

ERROR_MODEL_JSON = "error_model.json"
FORMAT = "ualpr-error-model"
VERSION = 1


@dataclass(frozen=True)
class ErrorModel:
    """p(error) = sigmoid(intercept + coef . (x - mean) / scale) over the named features."""

    features: tuple[str, ...]
    mean: tuple[float, ...]
    scale: tuple[float, ...]
    coef: tuple[float, ...]
    intercept: float
    info: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        n = len(self.features)
        if not n or not len(self.mean) == len(self.scale) == len(self.coef) == n:
            raise UalprError("an error model needs one mean, scale and coefficient per feature")
        numbers = (*self.mean, *self.scale, *self.coef, self.intercept)
        if not all(math.isfinite(v) for v in numbers) or min(self.scale) <= 0:
            raise UalprError("an error model's numbers must be finite and its scales > 0")

    def columns(self, names: Sequence[str]) -> list[int]:
        """Where this model's features sit among `names` (the evidence's columns)."""
        missing = [f for f in self.features if f not in names]
        if missing:
            raise UalprError(f"the error model reads feature(s) {', '.join(missing)} that the "
                             f"evidence lacks (it has: {', '.join(names)})")
        return [list(names).index(f) for f in self.features]

    def p_error(self, evidence: np.ndarray, names: Sequence[str]) -> np.ndarray:
        """P(top-1 wrong) per row of `evidence` (N, len(names))."""
        x = np.asarray(evidence, np.float64)[:, self.columns(names)]
        z = (x - np.asarray(self.mean)) / np.asarray(self.scale) @ np.asarray(self.coef)
        z = z + self.intercept
        return 0.5 * (1.0 + np.tanh(0.5 * z))  # the logistic function, without overflow

    # ------------------------------------------------------------------ persistence
    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": VERSION, "kind": "logistic regression",
                "features": list(self.features), "mean": list(self.mean),
                "scale": list(self.scale), "coef": list(self.coef),
                "intercept": self.intercept, "info": self.info}

    @classmethod
    def from_dict(cls, record: Any, where: str = "error model") -> ErrorModel:
        if not isinstance(record, dict) or record.get("format") != FORMAT:
            raise DataFormatError(f"{where}: not a ualpr error model (format {FORMAT!r})")
        if record.get("version") != VERSION:
            raise DataFormatError(f"{where}: error model version {record.get('version')!r}; "
                                  f"this ualpr reads version {VERSION}")
        try:
            features = tuple(str(f) for f in record["features"])
            numbers = {k: tuple(float(v) for v in record[k]) for k in ("mean", "scale", "coef")}
            intercept = float(record["intercept"])
        except (KeyError, TypeError, ValueError) as exc:
            raise DataFormatError(f"{where}: damaged error model ({type(exc).__name__}: "
                                  f"{exc})") from None
        info = record.get("info") if isinstance(record.get("info"), dict) else {}
        try:
            return cls(features, intercept=intercept, info=info, **numbers)
        except UalprError as exc:
            raise DataFormatError(f"{where}: {exc}") from None

    def save(self, path: str | Path) -> None:
        write_text_atomic(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> ErrorModel:
        return cls.from_dict(read_json(path, "error model"), str(path))


def redundant_native(evidence: np.ndarray, names: Sequence[str],
                     chosen: Sequence[str]) -> tuple[str, ...]:
    """("native",) when the base method's native uncertainty is minus the top-1 similarity on
    every row (Standard's): a second copy of `s1` only halves the regulariser's hold on it."""
    if "native" not in chosen or "s1" not in chosen:
        return ()
    cols = list(names)
    native, s1 = evidence[:, cols.index("native")], evidence[:, cols.index("s1")]
    return ("native",) if np.array_equal(native, -s1) else ()


def fit_error_model(evidence: np.ndarray, wrong: np.ndarray, names: Sequence[str],
                    features: Sequence[str] | None = None, c: float = 1.0,
                    info: dict[str, Any] | None = None) -> ErrorModel:
    """Logistic regression of `wrong` (1 = the top-1 was wrong) on the `features` (default all
    `names`) of `evidence` (N, len(names)), L2-regularised with inverse strength `c`, on
    features standardised by their mean and standard deviation (1 for a constant feature)."""
    from sklearn.linear_model import LogisticRegression

    x_all = np.asarray(evidence, np.float64)
    y = np.asarray(wrong).astype(bool)
    if x_all.ndim != 2 or x_all.shape[1] != len(names) or len(y) != len(x_all):
        raise UalprError(f"evidence {x_all.shape} does not match {len(names)} features and "
                         f"{len(y)} labels")
    if not np.isfinite(x_all).all():
        raise UalprError("the evidence holds non-finite values")
    if y.all() or not y.any():
        raise UalprError(f"the error model needs both right and wrong top-1s to learn from; "
                         f"got {int(y.sum())} wrong of {len(y)}")
    chosen = tuple(features or names)
    dropped = redundant_native(x_all, names, chosen)
    chosen = tuple(f for f in chosen if f not in dropped)
    x = x_all[:, [list(names).index(f) for f in chosen]]
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    scale = np.where(std > 1e-12, std, 1.0)
    model = LogisticRegression(C=c, max_iter=1000)
    model.fit((x - mean) / scale, y)
    record = {"rows": int(len(y)), "wrong": int(y.sum()), "c": c,
              **({"dropped": list(dropped)} if dropped else {}), **(info or {})}
    return ErrorModel(chosen, tuple(map(float, mean)), tuple(map(float, scale)),
                      tuple(map(float, model.coef_[0])), float(model.intercept_[0]), record)
