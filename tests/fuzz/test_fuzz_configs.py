"""Fuzzing config loading: the shipped worlds, training, benchmark and method configs with
values replaced, keys added or removed, and their YAML text mutated, are loaded or refused as one
ConfigError (never a traceback, never a config that plans for ever)."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml
from fuzzing import mutated, outcome, scratch
from hypothesis import given
from hypothesis import strategies as st

from ualpr.benchmark.config import load_benchmark_config
from ualpr.data.synthetic.config import load_config as load_worlds
from ualpr.methods import load_method_config
from ualpr.training.config import load_config as load_training

pytestmark = pytest.mark.fuzz

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
LOADERS = {"worlds": load_worlds, "train": load_training, "benchmark": load_benchmark_config,
           "methods": load_method_config}
BASES = {kind: [yaml.safe_load(p.read_text()) for p in sorted((CONFIGS / kind).glob("*.yaml"))]
         for kind in LOADERS}
TEXTS = {kind: [p.read_bytes() for p in sorted((CONFIGS / kind).glob("*.yaml"))]
         for kind in LOADERS}

SCALARS = st.one_of(
    st.integers(-10 ** 25, 10 ** 25), st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(), st.none(), st.text(max_size=8),
    st.sampled_from([0, -1, 1, 2 ** 63, 0.5, 1e9, 1e-9, "", "auto", "cuda", "standard", "x.yaml",
                     [], {}, [1, 2], {"a": 1}, [0.5, 0.1], ["new", "revisit"]]),
)


def _paths(obj, prefix=()):
    """Every (path, value) of a nested config, containers included."""
    yield prefix, obj
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


@st.composite
def edited(draw: st.DrawFn, kind: str) -> dict:
    """A shipped config with a few values replaced, keys added or deleted."""
    config = copy.deepcopy(draw(st.sampled_from(BASES[kind])))
    for _ in range(draw(st.integers(1, 3))):
        places = [p for p, _ in _paths(config) if p]
        if not places:
            break
        path = draw(st.sampled_from(places))
        parent = config
        for key in path[:-1]:
            parent = parent[key]
        action = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
        if action == "replace":  # copies: a drawn [] or {} must not be edited in place later
            parent[path[-1]] = copy.deepcopy(draw(SCALARS))
        elif action == "delete" and isinstance(parent, dict):
            del parent[path[-1]]
        elif isinstance(parent, dict):
            parent[draw(st.sampled_from(["extra", "seed", "name", "runs"]))] = copy.deepcopy(
                draw(SCALARS))
    return config


def _load(kind: str, text: bytes):
    folder = scratch(f"config-{kind}")
    path = folder / "c.yaml"
    path.write_bytes(text)
    return outcome(f"configs.{kind}", lambda: LOADERS[kind](path), path)


@given(st.sampled_from(sorted(LOADERS)).flatmap(lambda k: st.tuples(st.just(k), edited(k))))
def test_edited_configs(case):
    kind, config = case
    _load(kind, yaml.safe_dump(config, allow_unicode=True).encode("utf-8", "surrogatepass"))


@given(st.sampled_from(sorted(LOADERS)).flatmap(
    lambda k: st.tuples(st.just(k), st.sampled_from(TEXTS[k]).flatmap(mutated))))
def test_mutated_config_text(case):
    kind, text = case
    _load(kind, text)


YAML_PIECES = st.sampled_from([
    "seed: 1\n", "a: &x [1, 2]\n", "b: *x\n", "c: *nope\n", "[", "]", "{", "}", "- ", "  ",
    "!!python/object:os.system ''\n", "!!binary '###'\n", "d: 2020-13-45\n", "e: .inf\n",
    "f: .nan\n", "? [a]\n: b\n", "%YAML 1.1\n", "---\n", "...\n", "g: !!float 'x'\n",
    "h: 0x_\n", "i: 1_000\n", "\t", "\x00", "\ufeff", "j: '\\x'\n", "k: \"\\ud800\"\n",
    "environments: []\n", "model: {name: minkloc3d, kwargs: {planes: [-1]}}\n",
])


@given(st.sampled_from(sorted(LOADERS)),
       st.lists(YAML_PIECES, max_size=8).map("".join))
def test_yaml_pieces(kind, text):
    _load(kind, text.encode("utf-8", "surrogatepass"))
