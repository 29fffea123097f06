"""Every uncertainty method works with every network: Standard, PPE, STUN, MC Dropout,
Ensembles and the distilled ensemble around MinkLoc3D, PointNetVLAD and TransLoc3D (tiny
kwargs, untrained weights)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
import torch
from torch import nn

from ualpr.embeddings import Matches
from ualpr.errors import ConfigError
from ualpr.methods import method_class
from ualpr.methods.dropout import dropout_modules
from ualpr.methods.embedding import embed_clouds
from ualpr.models import build_model

TINY: dict[str, dict[str, Any]] = {
    "minkloc3d": dict(quantization_step=0.05, planes=(8, 16, 16), output_dim=16),
    "pointnetvlad": dict(feature_size=32, clusters=4, output_dim=16, input_transform=False,
                         feature_transform=False),
    "transloc3d": dict(quantization_step=0.05, planes=(8, 16), channels=16, heads=2,
                       memory_units=8, clusters=4, output_dim=16),
}
METHODS = ["standard", "ppe", "stun", "dropout", "ensemble", "distilled", "packed"]
SIZE = {"dropout": 3, "ensemble": 2, "distilled": 3, "packed": 2}
WIDTH = {"distilled": 3}  # descriptors per cloud: the distilled heads are concatenated
PACKABLE = {"minkloc3d"}  # networks whose layers can be grouped (`groups`)


def factory(network: str) -> Callable[..., nn.Module]:
    """`make_network(seed, **overrides)`, as `Method.untrained` expects."""

    def make(seed: int, **overrides: Any) -> nn.Module:
        torch.manual_seed(seed)
        return build_model(network, **{**TINY[network], **overrides})

    return make


def clouds(n: int, seed: int, points: int = 128) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, points, 3, generator=g) * 2 - 1


@pytest.mark.parametrize("network", sorted(TINY))
@pytest.mark.parametrize("name", METHODS)
def test_embed_and_match_give_finite_matches_with_both_uncertainties(name: str,
                                                                     network: str) -> None:
    cls = method_class(name)
    if name == "packed" and network not in PACKABLE:
        with pytest.raises(ConfigError, match="groups"):
            cls.untrained(factory(network), SIZE[name])
        return
    method = cls.untrained(factory(network), SIZE.get(name, 1))
    method.batch_size = 3  # several batches, the last one short
    query, database = method.embed(clouds(4, 0)), method.embed(clouds(7, 1))
    members = len(method.members) * (method.passes if method.stochastic else 1)
    dim = 16 * WIDTH.get(name, 1)
    assert query.mean.shape == (members, 4, dim) and database.mean.shape == (members, 7, dim)
    if name in ("ppe", "stun"):
        assert query.variance is not None and query.variance.shape == query.mean.shape
    matches = method.match(query, database, k=3)
    assert isinstance(matches, Matches)
    assert matches.indices.shape == (4, 3) and matches.scores.shape == (4, 3)
    assert ((matches.indices >= 0) & (matches.indices < 7)).all()
    for u in (matches.uncertainty, matches.similarity_uncertainty):
        assert u.shape == (4,) and torch.isfinite(u).all()
    assert torch.isfinite(matches.scores).all()


@pytest.mark.parametrize("network", sorted(TINY))
def test_mc_dropout_passes_differ_only_through_the_dropout_modules(network: str) -> None:
    method = method_class("dropout").untrained(factory(network), 3)
    net = method.members[0]
    drops = dropout_modules(net)
    assert len(drops) == 1 and drops[0].p == 0.5  # each network has exactly one dropout slot
    stats = {k: v.clone() for k, v in net.state_dict().items()}
    x = clouds(4, 2)
    e = method.embed(x)
    assert not torch.allclose(e.mean[0], e.mean[1], atol=1e-6)
    assert not torch.allclose(e.mean[1], e.mean[2], atol=1e-6)
    for k, v in net.state_dict().items():  # batch norm statistics never moved
        assert torch.equal(v, stats[k]), k
    for d in drops:  # with the dropout modules inert, the stochastic passes are identical
        d.p = 0.0
    inert = embed_clouds([net], x, passes=3, stochastic=True)
    assert torch.equal(inert.mean[0], inert.mean[1]) and torch.equal(inert.mean[1],
                                                                     inert.mean[2])
    net.eval()
    with torch.no_grad():
        torch.testing.assert_close(inert.mean[0], net(x), atol=1e-5, rtol=1e-5)
