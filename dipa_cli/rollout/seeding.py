"""All seeding in one place: every episode's env seed and generator derive from the root
seed, a purpose ("collect", "evaluate") and the episode's coordinates, so collection and
evaluation never share seeds and adding episodes never changes earlier ones."""

from __future__ import annotations

import zlib

import numpy as np


def episode_seed(root_seed: int, purpose: str, *coords: int) -> tuple[int, np.random.Generator]:
    """(env reset seed, generator for the operator and the disturbance) of one episode."""
    seq = np.random.SeedSequence([root_seed, zlib.crc32(purpose.encode()), *coords])
    env_seq, rng_seq = seq.spawn(2)
    return int(env_seq.generate_state(1)[0]), np.random.default_rng(rng_seq)
