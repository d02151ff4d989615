"""torch's CPU threads in this process, for code outside ``learning`` that must not import torch itself."""

from __future__ import annotations


def set_torch_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
