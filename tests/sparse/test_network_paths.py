"""Fast paths the sparse backend's speed work added to MinkLoc3D: same values and gradients."""

from __future__ import annotations

import torch

from ualpr.models.minkloc3d import MinkLoc3D


def _clouds(b: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return (torch.rand(b, 600, 3, generator=g, dtype=torch.float64) * 2 - 1) * 0.3


def test_fused_top_down_gradients_equal_unfused() -> None:
    torch.manual_seed(0)
    fused = MinkLoc3D(planes=(8, 16, 16), output_dim=32).double().train()
    plain = MinkLoc3D(planes=(8, 16, 16), output_dim=32, fuse_top_down=False).double().train()
    plain.load_state_dict(fused.state_dict())
    c = _clouds(2)
    r = torch.randn(2, 32, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    (fused(c) * r).sum().backward()
    (plain(c) * r).sum().backward()
    for (name, a), (_, b) in zip(fused.named_parameters(), plain.named_parameters()):
        torch.testing.assert_close(a.grad, b.grad, msg=name)


def test_eval_batch_norm_folding_equals_unfolded(monkeypatch) -> None:
    """In eval mode conv + batch norm run as one convolution with a bias; values and gradients
    (a frozen-statistics fine-tune) equal the separate layers'."""
    from ualpr.models import minkloc3d
    from ualpr.sparse import SparseBatchNorm

    torch.manual_seed(0)
    for block in ("basic", "eca"):
        m = MinkLoc3D(planes=(8, 16, 16), output_dim=32, block=block).double()
        g = torch.Generator().manual_seed(2)
        for mod in m.modules():  # non-trivial statistics and affine parameters
            if isinstance(mod, SparseBatchNorm):
                c = mod.bn.num_features
                mod.bn.running_mean.copy_(torch.randn(c, generator=g, dtype=torch.float64))
                mod.bn.running_var.copy_(torch.rand(c, generator=g, dtype=torch.float64) + 0.5)
                with torch.no_grad():
                    mod.bn.weight.copy_(torch.randn(c, generator=g, dtype=torch.float64))
                    mod.bn.bias.copy_(torch.randn(c, generator=g, dtype=torch.float64))
        m.eval()
        c = _clouds(2)
        folded = m(c)
        folded.sum().backward()
        grads = {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}
        m.zero_grad()
        with monkeypatch.context() as mp:
            mp.setattr(minkloc3d, "conv_bn", lambda conv, bn, x: bn(conv(x)))
            plain = m(c)
            plain.sum().backward()
        torch.testing.assert_close(folded, plain)
        for n, p in m.named_parameters():
            if p.grad is not None:
                torch.testing.assert_close(grads[n], p.grad, msg=n)


def test_observed_modules_are_called() -> None:
    """Hooks and instance-level forward overrides (memoisation of MC Dropout passes) still see
    every conv and batch-norm call: the folded fast path is skipped for them."""
    m = MinkLoc3D(planes=(8, 16, 16), output_dim=32).double().eval()
    c = _clouds(1)
    with torch.no_grad():
        fast = m(c)
        seen = []
        h = m.backbone.conv0.register_forward_hook(lambda mod, i, o: seen.append(1))
        lateral = m.backbone.conv1x1[1]
        lateral.forward = lateral.forward  # an instance-level override, as a memo would install
        hooked = m(c)
        h.remove()
        del lateral.forward
    assert seen == [1]
    torch.testing.assert_close(hooked, fast)
