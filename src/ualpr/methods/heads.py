"""A network followed by a function of its descriptor: the shape of PPE, STUN and the
distilled ensemble.

Each of them computes something from the base network's pooled descriptor (a variance, M
heads). Subclasses define only `from_descriptor`; this base delegates `prepare` /
`forward_prepared` to the network, so the wrapped network still shares its quantisation and
kernel maps with the other members of a batch (see `ualpr.methods.embedding`).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ualpr.methods.embedding import prepare_signature


def descriptor_dim(net: nn.Module, clouds: torch.Tensor | None = None) -> int:
    """The length of `net`'s descriptor: one forward pass in eval mode (`net` is left in it) on
    `clouds[:1]`, or on 256 points drawn uniformly in [-1, 1]^3 by torch's global generator."""
    if clouds is None:
        device = next((p.device for p in net.parameters()), torch.device("cpu"))
        clouds = torch.rand(1, 256, 3, device=device) * 2 - 1
    with torch.no_grad():
        return int(net.eval()(clouds[:1]).shape[-1])


class OnDescriptor(nn.Module):
    """`forward(clouds) = from_descriptor(net(clouds))`."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def from_descriptor(self, d: torch.Tensor) -> Any:
        raise NotImplementedError

    def forward(self, clouds: torch.Tensor) -> Any:
        return self.from_descriptor(self.net(clouds))

    def prepare(self, clouds: torch.Tensor) -> Any:
        return self.net.prepare(clouds)

    def forward_prepared(self, x: Any) -> Any:
        return self.from_descriptor(self.net.forward_prepared(x))

    def prepare_signature(self) -> Any:
        """The network's: None (plain forward) when it cannot prepare."""
        return prepare_signature(self.net)
