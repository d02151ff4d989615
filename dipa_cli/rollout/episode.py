"""One operator-driven episode: where a task, an operator and the disturbance meet.

The operator decides the mode and gives clean manual actions; on manual steps ε ~ N(0, Σ) is
added to the executed action; automatic steps run the task's automatic policy undisturbed.
Both the clean action and ε are recorded, so the label stays clean.
"""

from __future__ import annotations

import time

import numpy as np

from dipa_cli.dataset.episode import Episode
from dipa_cli.dataset.layout import video_key


class Disturbance:
    """Zero-mean Gaussian disturbance with a diagonal (variances) or full covariance Σ."""

    def __init__(self, sigma, action_dim: int):
        sigma = np.zeros(action_dim) if sigma is None else np.asarray(sigma, np.float64)
        if sigma.ndim == 1:
            if sigma.shape != (action_dim,) or np.any(sigma < 0):
                raise ValueError(f"Σ must be {action_dim} non-negative variances, got {sigma.tolist()}")
            # the standard deviations: their product with z is diag(σ)^½ @ z (the other terms
            # are zeros) without a matrix product
            self._factor = np.sqrt(sigma)
        else:
            if sigma.shape != (action_dim, action_dim):
                raise ValueError(f"Σ must be {action_dim}×{action_dim}, got shape {sigma.shape}")
            eigval, eigvec = np.linalg.eigh((sigma + sigma.T) / 2)
            if eigval.min() < -1e-12 * max(1.0, eigval.max()):
                raise ValueError("Σ is not positive semi-definite")
            self._factor = eigvec * np.sqrt(np.clip(eigval, 0, None))
        self.action_dim = action_dim
        self.is_zero = not np.any(self._factor)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        z = rng.standard_normal(self.action_dim)
        return (self._factor * z if self._factor.ndim == 1 else self._factor @ z).astype(np.float32)

    def executed_on(self, clean: np.ndarray, rng: np.random.Generator, bound, low, high) -> np.ndarray:
        """The disturbance that runs on ``clean``: a sample clipped to the task's per-dimension
        ``bound`` (None: none), the action then clipped to the env's ``low``..``high``; returned
        as executed minus clean, so that ``clean + ε`` is exactly what ran. (Clipped as
        ``np.clip`` clips, by ``np.minimum`` of ``np.maximum``, at a third of its cost.)"""
        sample = self.sample(rng)
        if bound is not None:
            sample = np.minimum(np.maximum(sample, -bound), bound)
        return np.minimum(np.maximum(clean + sample, low), high) - clean


def run_operator_episode(task, env, operator, *, seed: int, disturbance: Disturbance,
                         rng: np.random.Generator, iteration: int, cameras: tuple[str, ...] = (),
                         camera_size: tuple[int, int] = (128, 128)) -> Episode:
    """Run one episode of ``operator`` on ``env`` (made by ``task.make_env()``).

    ``seed`` seeds the env's reset; ``rng`` drives the operator's and the disturbance's
    randomness. Runs until the env reports success (``terminated``), ``truncated``, the
    operator quits, or ``task.max_steps``. ε is clipped to the task's ``disturbance_bound``
    where it states one, a disturbed action beyond the env's action bounds is clipped, and ε is
    recorded as what was executed minus the clean action, so that ``action + disturbance`` is
    exactly what ran. ``cameras`` (of ``task.cameras``) are rendered at ``camera_size`` (width,
    height) as each step begins: frame t shows state t.
    """
    n, a_dim = task.max_steps, len(task.action_names)
    states = np.empty((n, len(task.state_names)), np.float32)
    actions = np.empty((n, a_dim), np.float32)
    eps = np.zeros((n, a_dim), np.float32)
    modes = np.empty(n, np.int64)
    manual = [m.manual for m in task.modes]
    low, high = env.action_space.low, env.action_space.high
    bound = task.disturbance_bound

    state, _ = env.reset(seed=seed)
    operator.reset(state, rng=rng)
    mode = task.cycle[0]
    success = False
    started = time.perf_counter()
    frames: dict[str, list[np.ndarray]] = {name: [] for name in cameras}
    t = 0
    while t < n:
        if cameras:
            for name, frame in env.unwrapped.render_cameras(cameras, *camera_size).items():
                frames[name].append(frame)
        mode = operator.next_mode(state, mode)
        if manual[mode]:
            clean = operator.act(state, mode)
            if not disturbance.is_zero:
                eps[t] = disturbance.executed_on(clean, rng, bound, low, high)
            operator.executed(eps[t])
        else:
            clean = task.auto_action(mode, state)
        states[t], actions[t], modes[t] = state, clean, mode
        state, _, terminated, truncated, _ = env.step(actions[t] + eps[t])
        t += 1
        if terminated:
            success = True
            break
        if truncated or operator.done():
            break
    return Episode(state=states[:t], action=actions[:t], disturbance=eps[:t], mode=modes[:t],
                   iteration=iteration, operator_kind=operator.kind, operator_id=operator.id,
                   seed=seed, success=success, duration_s=time.perf_counter() - started,
                   images={video_key(name): np.stack(shots) for name, shots in frames.items()})
