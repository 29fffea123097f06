"""MLS retrieval (chunked, memory-bounded) against a brute-force loop, and PPE's Matches."""

from __future__ import annotations

import torch
from methods_toy import TinyNet

from ualpr.embeddings import Embeddings
from ualpr.methods.ppe import PPE, PPEHead, PPENetwork, mls_pairs, mls_topk


def _data(nq: int, nd: int, dim: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(nq, dim, generator=g, dtype=torch.float64),
            torch.rand(nq, dim, generator=g, dtype=torch.float64) + 0.05,
            torch.randn(nd, dim, generator=g, dtype=torch.float64),
            torch.rand(nd, dim, generator=g, dtype=torch.float64) + 0.05)


def test_mls_topk_equals_brute_force_for_every_block_size() -> None:
    qm, qv, dm, dv = _data(7, 23, 5)
    brute = torch.tensor([[float(mls_pairs(qm[i], qv[i], dm[j], dv[j])) for j in range(23)]
                          for i in range(7)], dtype=torch.float64)
    want_val, want_idx = torch.sort(brute, dim=1, descending=True)
    for max_elements in (1, 7, 40, 1 << 20):  # one entry per block ... everything in one block
        idx, val = mls_topk(qm, qv, dm, dv, k=4, max_elements=max_elements)
        assert torch.equal(idx, want_idx[:, :4])
        assert torch.allclose(val, want_val[:, :4])


def test_mls_topk_caps_k_at_the_database_size() -> None:
    qm, qv, dm, dv = _data(2, 3, 4)
    idx, val = mls_topk(qm, qv, dm, dv, k=10)
    assert idx.shape == val.shape == (2, 3)


def test_ppe_match_uses_mls_and_reports_both_uncertainties() -> None:
    qm, qv, dm, dv = _data(4, 9, 6)
    method = PPE([PPENetwork(TinyNet(), PPEHead(16, 8))])
    m = method.match(Embeddings(qm, qv), Embeddings(dm, dv), k=3)
    idx, val = mls_topk(qm, qv, dm, dv, k=3)
    assert torch.equal(m.indices, idx)
    assert torch.allclose(m.uncertainty, -val[:, 0])
    top1 = dm[idx[:, 0]]
    cos = torch.nn.functional.cosine_similarity(qm, top1, dim=1)
    assert torch.allclose(m.similarity_uncertainty, -cos.to(m.similarity_uncertainty.dtype))


def test_ppe_head_training_is_reproducible_with_two_threads() -> None:
    """The MLS loss gathers pairs with repeated rows; its backward must sum them in a fixed
    order (an accumulating index_put did not, so PPE heads differed between runs)."""
    from ualpr.methods.ppe import mls_loss

    g = torch.Generator().manual_seed(0)
    d = torch.randn(128, 256, generator=g)
    mask = torch.rand(128, 128, generator=g) < 0.1

    def train() -> torch.Tensor:
        torch.manual_seed(0)
        head = PPEHead(256, 256).train()
        net = PPENetwork(torch.nn.Identity(), head)
        opt = torch.optim.Adam(head.parameters(), lr=0.01)
        for _ in range(20):
            mu, var = net.from_descriptor(d)
            loss = mls_loss(mu, var, mask)
            opt.zero_grad()
            loss.backward()
            opt.step()
        return torch.cat([p.detach().flatten() for p in head.parameters()])

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        first, second = train(), train()
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(first, second)
