"""The one interface every uncertainty method implements, and the registry that finds them.

A method turns clouds into `Embeddings` (`embed`) and embeddings into `Matches` (`match`), where
`Matches.uncertainty` is the method's own score (MLS, STUN variance, member variance, ...) and
`Matches.similarity_uncertainty` is -(mean) cosine similarity of the predicted match, so both can
be compared on the same queries. A subclass that sets `name` registers itself; `ualpr.methods`
imports every module of this package on first lookup, so adding a method is one file plus one
config under `configs/methods/`, with no list to edit and no `if method == ...` anywhere.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import nn

from ualpr.embeddings import Embeddings, Matches
from ualpr.errors import ConfigError, UalprError

_REGISTRY: dict[str, type[Method]] = {}
NetworkFactory = Callable[..., nn.Module]


def parse_options(cls: type, values: Mapping[str, Any] | None, where: str) -> Any:
    """Build dataclass `cls` from a config mapping; unknown keys, and values of the wrong type
    for their field (a string for an int, a negative or non-finite number), are an error that
    names them.

    Typos in a config must not silently fall back to a default (a dropout rate of 0.5 that was
    meant to be 0.1 would still 'work'), nor fail as a traceback deep inside training.
    """
    if values is not None and not isinstance(values, Mapping):
        raise ConfigError(f"{where}: expected a mapping of options, found "
                          f"{type(values).__name__}")
    values = dict(values or {})
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(map(str, values)) - set(known))
    if unknown:
        raise ConfigError(
            f"{where}: unknown option(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})"
        )
    hints = typing.get_type_hints(cls)
    for name, value in values.items():
        tp = hints.get(name, Any)
        if typing.get_origin(tp) is typing.Literal and value not in typing.get_args(tp):
            choices = " or ".join(repr(a) for a in typing.get_args(tp))
            raise ConfigError(f"{where}: {name} must be {choices}, got {_shown(value)}")
        if not _fits(value, tp):
            raise ConfigError(f"{where}: {name}: {_shown(value)} is not a valid "
                              f"{_type_name(tp)}")
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _fits(value: Any, tp: Any) -> bool:
    """Whether a config value fits a field's annotation; numbers must be finite and >= 0 (every
    numeric method option is a size, a count, a rate or a seed)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, a) for a in args)
    if tp is type(None):
        return value is None
    if origin is typing.Literal:
        return any(value == a and type(value) is type(a) for a in args)
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return type(value) is int and 0 <= value < 1 << 63
    if tp is float:
        return type(value) in (int, float) and math.isfinite(value) and 0 <= value <= 1e300
    if tp is str:
        return isinstance(value, str)
    if origin in (list, tuple):
        return isinstance(value, (list, tuple)) and all(
            _fits(v, args[0] if args else Any) for v in value)
    if origin is dict or tp is dict:
        return isinstance(value, dict)
    return True


def _type_name(tp: Any) -> str:
    text = getattr(tp, "__name__", None) or str(tp).replace("typing.", "")
    return {"int": "integer >= 0", "float": "finite number >= 0"}.get(text, text)


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:60] + "..."


@dataclass
class TrainRequest:
    """What `ualpr train --method NAME` passes to a method's `train_runs`.

    `config` is the base-network training config (`configs/train/*.yaml`) or None for the
    method's defaults; `method_train` is the `train:` section of the method config; `teacher` is
    the run folder of the method's `teacher_method` (a standard run for PPE and STUN, an
    ensemble run for the distilled ensemble); `member` restricts an
    ensemble to one member so a cluster can train members as separate jobs.
    """

    data: Path
    out: Path
    config: Path | None = None
    method_train: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    teacher: Path | None = None
    member: int | None = None
    seed: int | None = None  # None: the training config's seed (PPE / STUN: 0)
    resume: bool = False
    device: str | None = None  # None: the config's (auto = CUDA when available)
    progress: bool = True


class Method(ABC):
    """A set of member networks (M >= 1) run for `passes` forward passes each, plus a matcher.

    Every member is an `nn.Module` following the model contract (`forward(clouds (B, P, 3))`);
    probabilistic members return `(mean, variance)` instead of one tensor. Members that expose
    `prepare(clouds)` / `forward_prepared(x)` share one quantisation and its kernel maps per batch
    (see `ualpr.methods.embedding`).
    """

    name: ClassVar[str] = ""
    # How people read the method's name: every table, figure, the console and the README show
    # this (`display_name`); files and configs keep `name`. Empty: `name` itself.
    title: ClassVar[str] = ""
    # One of the paper's five methods (Standard, PPE, STUN, MC Dropout, Ensembles): the report's
    # figures draw these first, with the best method beyond them.
    paper: ClassVar[bool] = False
    Options: ClassVar[type]  # dataclass of the test-time options (config `options:`)
    TrainOptions: ClassVar[type]  # dataclass of the training options (config `train:`)
    # Everything other parts ask of a method is declared here, not discovered:
    # The method whose trained run(s) `TrainRequest.teacher` holds: a benchmark trains it first
    # and passes its run folder (PPE and STUN start from Standard; a distilled ensemble learns
    # from an ensemble). Methods that train from scratch ignore it.
    teacher_method: ClassVar[str] = "standard"
    # Its part in a benchmark: "baseline" (the method every table compares with, and everyone's
    # first teacher), "reference" (the ensemble whose gain one-pass methods are measured
    # against, and whose size the ablation varies), or "" (any other method).
    role: ClassVar[str] = ""
    # A sub-run folder that is the baseline's own network (same config and seed): a benchmark
    # links it instead of training it again (an ensemble's member_0).
    baseline_subrun: ClassVar[str | None] = None
    # Whether the answer (top-1 and U) for a query is the same for any database that holds
    # its own: the in-session protocol may then match a block of queries against the longest
    # database of the block and drop the too-recent entries, and a large map may be
    # preselected by cosine. False (the safe default): every query is matched against exactly
    # its own database. Declared True only by methods whose U reads the query and its top-1
    # alone; an uncertainty that reads the top-K or a second place, or a preselection among
    # the entries shown (Scan Context's ring keys), is not block-safe.
    block_safe: ClassVar[bool] = False
    # Whether `from_runs` needs trained run folders (a handcrafted descriptor needs none, so
    # `ualpr evaluate --method NAME` works without `--runs`).
    needs_runs: ClassVar[bool] = True
    # The uncertainty is P(top-1 wrong) (a learned error model): its calibration is reported
    # (`ece` in metrics.json) and a localizer reads P(correct) = 1 - U off it.
    uncertainty_is_error_probability: ClassVar[bool] = False
    # The top-K are the entries of highest mean member cosine similarity, so a cosine index
    # (`ualpr.evaluation.index`) may preselect a large map's candidates (PPE ranks by MLS).
    ranks_by_cosine: ClassVar[bool] = True
    # The arrays of a descriptor file (`ualpr evaluate --descriptors`) beside `descriptors` that
    # its matcher reads ("variance" for PPE and STUN); see `from_descriptors`.
    descriptor_arrays: ClassVar[tuple[str, ...]] = ()

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.name:
            if cls.name in _REGISTRY and _REGISTRY[cls.name] is not cls:
                raise RuntimeError(f"method name {cls.name!r} registered twice")
            _REGISTRY[cls.name] = cls

    def __init__(
        self,
        members: Sequence[nn.Module],
        *,
        passes: int = 1,
        seed: int = 0,
        batch_size: int = 16,
        device: str | torch.device = "cpu",
        matching_only: bool = False,
    ) -> None:
        if not members and not matching_only:
            raise ConfigError(f"method {self.name!r} needs at least one network")
        if passes < 1:
            raise ConfigError(f"method {self.name!r}: passes must be >= 1, got {passes}")
        self.device = torch.device(device)
        self.members = [m.to(self.device).eval() for m in members]
        self.passes = passes
        self.seed = seed
        self.batch_size = batch_size
        self._member_keys: list[int] | None = None  # dropout seeds, from the weights at first use

    # ------------------------------------------------------------------ the interface
    @property
    def stochastic(self) -> bool:
        """Whether embedding runs dropout at test time (only MC Dropout)."""
        return False

    def embed(self, clouds: torch.Tensor) -> Embeddings:
        """Descriptors (members x passes, N, L) of clouds (N, P, 3), in batches of `batch_size`."""
        from ualpr.methods.embedding import embed_clouds, member_keys_of

        self._networks()
        keys = None
        if self.stochastic:
            if self._member_keys is None:
                self._member_keys = member_keys_of(self.members)
            keys = self._member_keys
        return embed_clouds(
            self.members, clouds, passes=self.passes, stochastic=self.stochastic,
            seed=self.seed, batch_size=self.batch_size, device=self.device, member_keys=keys,
        )

    def embed_paths(
        self, root: str | Path, paths: Sequence[str], cache_dir: str | Path | None = None,
        desc: str | None = None,
    ) -> Embeddings:
        """Descriptors of the submaps `paths` under `root`, cached per member under `cache_dir`
        (`desc`: the name of a progress bar over the batches; None: no bar)."""
        from ualpr.methods.embedding import embed_paths

        self._networks()
        return embed_paths(
            self.members, root, paths, passes=self.passes, stochastic=self.stochastic,
            seed=self.seed, batch_size=self.batch_size, device=self.device, cache_dir=cache_dir,
            desc=desc,
        )

    def _networks(self) -> None:
        if not self.members:
            raise UalprError(f"method {self.name!r} was built to score descriptors from a file; "
                             "it has no networks to embed clouds with")

    @abstractmethod
    def match(self, query: Embeddings, database: Embeddings, k: int) -> Matches:
        """Top-k database entries for every query, with native and similarity-based uncertainty."""

    def raw_scan_recipe(self) -> Any:
        """How a raw scan becomes this method's input when no run holds a recipe (an
        `ualpr.data.recipe.InputRecipe`; a handcrafted descriptor's own), else None: a trained
        method reads its runs' recipe."""
        return None

    # ------------------------------------------------------------------ building and training
    @classmethod
    @abstractmethod
    def from_runs(
        cls, runs: Sequence[Path], options: Mapping[str, Any] | None = None,
        device: str | torch.device = "cpu",
    ) -> Method:
        """The method ready to evaluate, from the run folder(s) `ualpr train --method` wrote."""

    @classmethod
    @abstractmethod
    def train_runs(cls, request: TrainRequest) -> list[Path]:
        """Train what the method needs; return the run folder(s) `from_runs` takes."""

    @classmethod
    def from_descriptors(cls, options: Mapping[str, Any] | None = None) -> Method:
        """The method's matcher alone, for descriptors another framework computed (no networks:
        `embed` is refused). Methods that need their networks to match do not override it."""
        raise UalprError(f"method {cls.name!r} cannot score a descriptor file: its matching "
                         "needs its own networks (evaluate it with --runs instead)")

    @classmethod
    def member_subset(cls, runs: Sequence[Path], size: int) -> list[Path]:
        """The run folders of a smaller version of the method (its first `size` members), for
        the ensemble-size ablation; methods that are not ensembles of runs refuse."""
        raise UalprError(f"method {cls.name!r} has no members to take a subset of")

    @classmethod
    def size(cls, options: Mapping[str, Any] | None, train: Mapping[str, Any] | None) -> int:
        """Networks run per query (members x passes) under these config sections: the `size`
        `untrained` takes, so run-time rows match what is evaluated."""
        return 1

    @classmethod
    def train_cost(cls, train: Mapping[str, Any] | None, base_epochs: int) -> float:
        """Network-epochs its training takes in a benchmark, for the estimate of the time left
        (`base_epochs`: the base network's): its own `epochs` option where it has one, else one
        base network; nothing for a method with nothing to train. Rough by design."""
        if not cls.needs_runs:
            return 0.0
        epochs = getattr(parse_options(cls.TrainOptions, train, f"method {cls.name!r} train"),
                         "epochs", None)
        return float(epochs if type(epochs) is int else base_epochs)

    @classmethod
    def network_overrides(cls, train: Mapping[str, Any] | None) -> dict[str, Any]:
        """Model kwargs in which this method's networks differ from the base network under
        these `train:` options (a packed ensemble's width), so run-time rows build the network
        that is evaluated. Most methods change nothing."""
        return {}

    @classmethod
    @abstractmethod
    def untrained(cls, make_network: NetworkFactory, size: int) -> Method:
        """The method's structure around freshly initialised networks (run time, tests).

        `make_network(seed, **model_overrides)` builds one base network; `size` is the number
        of members or passes where the method has them.
        """


def method_class(name: str) -> type[Method]:
    """The registered method called `name`."""
    _discover()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ConfigError(
            f"unknown method {name!r} (known: {', '.join(sorted(_REGISTRY))})"
        ) from None


VERIFIED = "+verify"  # a method's row with its candidates verified geometrically


def display_name(name: str) -> str:
    """The one name a reader sees for method `name` (a registered name, `<name>+verify`, or
    anything else, shown as it is): `ensemble` is "Ensemble" in tables, figures and text alike."""
    if name.endswith(VERIFIED):
        return display_name(name.removesuffix(VERIFIED)) + " + verification"
    _discover()
    cls = _REGISTRY.get(name)
    return (cls.title or cls.name) if cls is not None else name


def method_names() -> list[str]:
    _discover()
    return sorted(_REGISTRY)


_DISCOVERED = False


def _discover() -> None:
    """Import every module of `ualpr.methods` once, so each method file registers its class."""
    global _DISCOVERED
    if _DISCOVERED:
        return
    import importlib
    import pkgutil

    import ualpr.methods as pkg

    for info in pkgutil.iter_modules(pkg.__path__):
        importlib.import_module(f"{pkg.__name__}.{info.name}")
    _DISCOVERED = True
