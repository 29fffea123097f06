"""On the real MinkLoc3D: members and passes share preparation, results unchanged.

Tiny widths keep it fast; what is checked is structural (same descriptors as one by one; the
bottom-up pass runs once for all dropout passes).
"""

from __future__ import annotations

import pytest
import torch

from ualpr.methods.embedding import embed_clouds, embed_one_by_one
from ualpr.methods.runtime import synthetic_clouds

minkloc3d = pytest.importorskip("ualpr.models.minkloc3d")

KW = dict(quantization_step=0.02, planes=(8, 16, 16), output_dim=32)


def _net(seed: int, **kw: object) -> torch.nn.Module:
    torch.manual_seed(seed)
    return minkloc3d.MinkLoc3D(**{**KW, **kw}).eval()


def _count_calls(module: torch.nn.Module) -> list[int]:
    """How often `module` really computes (a hook would also count calls answered from memo)."""
    calls = [0]
    original = module.forward

    def forward(*args: object, **kwargs: object) -> object:
        calls[0] += 1
        return original(*args, **kwargs)

    module.forward = forward
    return calls


def test_ensemble_members_share_quantisation_and_match_one_by_one() -> None:
    members = [_net(s) for s in range(3)]
    x = synthetic_clouds(3, points=512)
    shared = embed_clouds(members, x, batch_size=2)
    alone = embed_one_by_one(members, x, batch_size=2)
    torch.testing.assert_close(shared.mean, alone.mean, rtol=1e-5, atol=1e-6)


def test_dropout_passes_run_the_bottom_up_pass_once() -> None:
    net = _net(0, dropout=0.5)
    conv0 = _count_calls(net.backbone.conv0)
    tconv = _count_calls(net.backbone.tconvs[0])
    x = synthetic_clouds(2, points=512)
    shared = embed_clouds([net], x, passes=4, stochastic=True, seed=3, batch_size=2)
    assert conv0[0] == 1 and tconv[0] == 4  # trunk once; the part after dropout per pass
    alone = embed_one_by_one([net], x, passes=4, stochastic=True, seed=3, batch_size=2)
    torch.testing.assert_close(shared.mean, alone.mean, rtol=0, atol=0)
    assert not torch.equal(shared.mean[0], shared.mean[1])
    embed_clouds([net], x, passes=1, stochastic=False)
    assert conv0[0] == 1 + 4 + 1  # one-by-one: every pass; afterwards no memo is left
