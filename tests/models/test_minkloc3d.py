"""MinkLoc3D on the sparse backend: shapes, shared preparation, fusion, dropout, ECA, ME loading."""

from __future__ import annotations

import pytest
import torch
from plane_clouds import plane_clouds
from torch import nn

from ualpr.models import build_model
from ualpr.models.minkloc3d import MinkLoc3D, load_minkowski_state_dict
from ualpr.sparse import SparseConv3d, SparseConvTranspose3d, kernel_to_minkowski


def clouds(b: int = 2, n: int = 300, seed: int = 0, dtype=torch.float32) -> torch.Tensor:
    return plane_clouds(b, n, seed, dtype)


def model(**kw) -> MinkLoc3D:
    torch.manual_seed(0)
    return MinkLoc3D(**kw).double().eval()


def test_forward_shape_and_registry() -> None:
    m = build_model("minkloc3d")
    assert isinstance(m, MinkLoc3D)
    m.eval()
    with torch.no_grad():
        d = m(clouds(3))
    assert d.shape == (3, 256) and torch.isfinite(d).all()
    assert not torch.allclose(d[0], d[1])
    n_params = sum(p.numel() for p in m.parameters())
    assert 1.0e6 < n_params < 1.2e6  # MinkLoc3D has about 1.1M parameters


def test_prepared_shared_between_members_matches_forward() -> None:
    a, b = model(), model()
    with torch.no_grad():
        for p in b.parameters():
            p.mul_(0.9)
    c = clouds(2, dtype=torch.float64)
    x = a.prepare(c)
    n_maps = len(x.cache)
    assert n_maps > 0
    with torch.no_grad():
        da, db = a.forward_prepared(x), b.forward_prepared(x)
        torch.testing.assert_close(da, a(c))
        torch.testing.assert_close(db, b(c))
    assert len(x.cache) == n_maps  # all maps were built by prepare, none afterwards


def test_fused_top_down_equals_unfused() -> None:
    fused, plain = model(), model(fuse_top_down=False)
    plain.load_state_dict(fused.state_dict())
    c = clouds(2, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(fused(c), plain(c))


def test_training_step_gradients() -> None:
    m = MinkLoc3D().train()
    out = m(clouds(3))
    out.pow(2).sum().backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert m.pooling.p.grad.abs() > 0


def test_dropout_slot_is_an_nn_dropout_for_mc_dropout() -> None:
    m = model(dropout=0.5)
    drops = [mod for mod in m.modules() if isinstance(mod, nn.Dropout)]
    assert len(drops) == 1 and drops[0].p == 0.5
    c = clouds(2, dtype=torch.float64)
    with torch.no_grad():
        base = m(c)
        torch.testing.assert_close(m(c), base)  # eval: deterministic
        drops[0].train()  # MC Dropout: only dropout stochastic, batch norm stays in eval
        x = m.prepare(c)
        s1, s2 = m.forward_prepared(x), m.forward_prepared(x)
    assert not torch.allclose(s1, s2)
    assert all(not mod.training for mod in m.modules() if isinstance(mod, nn.BatchNorm1d))


def test_eca_blocks() -> None:
    m = model(block="eca")
    names = [n for n, _ in m.named_parameters() if ".eca." in n]
    assert len(names) == 3  # one ECA per stage
    with torch.no_grad():
        d = m(clouds(2, dtype=torch.float64))
    assert d.shape == (2, 256) and torch.isfinite(d).all()
    with pytest.raises(ValueError):
        MinkLoc3D(block="bottleneck")


def to_minkowski_state_dict(m: MinkLoc3D) -> dict[str, torch.Tensor]:
    """What a MinkowskiEngine MinkLoc3D checkpoint holds for the same network."""
    convs = {n: mod for n, mod in m.named_modules()
             if isinstance(mod, SparseConv3d | SparseConvTranspose3d)}
    out = {}
    for k, v in m.state_dict().items():
        prefix, _, leaf = k.rpartition(".")
        if prefix in convs and leaf == "weight":
            me = kernel_to_minkowski(v, convs[prefix].kernel_size)
            out["module." + prefix + ".kernel"] = me[0] if me.shape[0] == 1 else me
        else:
            out["module." + k] = v
    return out


def test_load_minkowski_state_dict_gives_the_same_network() -> None:
    src = model()
    with torch.no_grad():  # non-trivial BN statistics, so that they matter
        for mod in src.modules():
            if isinstance(mod, nn.BatchNorm1d):
                mod.running_mean.uniform_(-0.1, 0.1)
                mod.running_var.uniform_(0.5, 1.5)
    sd = to_minkowski_state_dict(src)
    assert "module.backbone.conv0.kernel" in sd and "module.pooling.p" in sd
    assert "module.backbone.bn0.bn.weight" in sd
    assert "module.backbone.blocks.1.0.downsample.0.kernel" in sd
    dst = MinkLoc3D().double().eval()
    missing, unexpected = load_minkowski_state_dict(dst, sd)
    assert missing == [] and unexpected == []
    c = clouds(2, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(dst(c), src(c))
    # the kernel really was reordered (x fastest in the checkpoint, z fastest here)
    me = sd["module.backbone.conv0.kernel"]
    assert not torch.equal(me, dst.backbone.conv0.weight)
