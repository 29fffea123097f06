"""The packed ensemble method: one packed network, matched exactly as an ensemble of its
members (cut out as narrow networks) would be."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from ualpr.errors import ConfigError, UalprError
from ualpr.methods import method_class
from ualpr.methods.ensemble import Ensemble
from ualpr.methods.packed import PackedEnsemble
from ualpr.models.minkloc3d import MinkLoc3D
from ualpr.models.packed import member_state_dict


def _clouds(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 300, 3, generator=g) * 2 - 1


@pytest.mark.parametrize("uncertainty", ["similarity", "variance"])
def test_packed_matches_as_the_ensemble_of_its_members(uncertainty: str) -> None:
    torch.manual_seed(0)
    packed = MinkLoc3D(quantization_step=0.05, planes=(8, 16, 16), output_dim=16, groups=2)
    members = []
    for g in range(2):
        narrow = MinkLoc3D(quantization_step=0.05, planes=(4, 8, 8), output_dim=8)
        narrow.load_state_dict(member_state_dict(packed, g, 2))
        members.append(narrow)
    method = PackedEnsemble([packed], uncertainty=uncertainty, batch_size=3)
    ensemble = Ensemble(members, uncertainty=uncertainty, batch_size=3)
    q, db = _clouds(4, 1), _clouds(9, 2)
    got = method.match(method.embed(q), method.embed(db), k=5)
    want = ensemble.match(ensemble.embed(q), ensemble.embed(db), k=5)
    assert torch.equal(got.indices, want.indices)
    for a, b in ((got.scores, want.scores), (got.uncertainty, want.uncertainty),
                 (got.similarity_uncertainty, want.similarity_uncertainty)):
        assert torch.allclose(a, b, atol=1e-5)


def test_size_untrained_and_options() -> None:
    cls = method_class("packed")
    assert cls.size({}, {}) == 4 and cls.size({}, {"members": 2}) == 2

    def make(seed: int, **overrides):
        torch.manual_seed(seed)
        return MinkLoc3D(quantization_step=0.05, planes=(8, 16, 16), output_dim=16, **overrides)

    method = cls.untrained(make, 4)
    assert method.groups == 4 and len(method.members) == 1
    with pytest.raises(ConfigError, match="2 members"):
        PackedEnsemble([make(0)], uncertainty="variance")
    with pytest.raises(ConfigError, match="members must be"):
        cls.size({}, {"members": 0})


def test_a_plain_run_is_not_a_packed_one(monkeypatch, tmp_path: Path) -> None:
    import ualpr.methods.packed as packed

    monkeypatch.setattr(packed, "load_network", lambda p: MinkLoc3D(planes=(8, 16, 16),
                                                                    output_dim=16))
    with pytest.raises(UalprError, match="not a packed network"):
        PackedEnsemble.from_runs([tmp_path])


def test_network_overrides_carry_members_and_width() -> None:
    cls = method_class("packed")
    assert cls.network_overrides({}) == {"groups": 4}
    assert cls.network_overrides({"members": 4, "planes": [48, 96, 96], "output_dim": 384}) == {
        "groups": 4, "planes": [48, 96, 96], "output_dim": 384}
    with pytest.raises(ConfigError, match="multiples of members"):
        cls.network_overrides({"members": 4, "planes": [48, 96, 90]})
    assert method_class("standard").network_overrides({}) == {}
