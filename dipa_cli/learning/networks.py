"""The torch network every learned policy uses: an MLP, input → 64 → 64 → output (paper, after
DART). Training only; inference reads the saved tensors with numpy (``system.py``)."""

from __future__ import annotations

import torch
from torch import nn


class MLP(nn.Module):
    """Linear layers with ReLU between them and a linear output.

    The parameter names ``linears.{i}.weight`` / ``linears.{i}.bias`` are the checkpoint format
    that ``system.NumpyMLP`` reads.
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        dims = [in_dim, *hidden, out_dim]
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for linear in self.linears[:-1]:
            x = torch.relu(linear(x))
        return self.linears[-1](x)
