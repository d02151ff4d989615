"""The episode loop: where a task, its env, the disturbance and whoever drives meet.

One loop runs every episode dipa records or tests (``run_episodes``): at each control step the
cameras are rendered (frame t shows state t), the driver picks the mode, the stall rule may end
the episode, the driver gives the action (and ε), the env steps; the episode ends on success
(``terminated``), ``truncated``, the driver being done, or ``task.max_steps``. A driver
(``Driver``) is who acts:

- ``OperatorDriver``: the operator decides the mode and gives clean manual actions; on manual
  steps ε ~ N(0, Σ) is added to the executed action; automatic steps run the task's automatic
  policy undisturbed. Both the clean action and ε are recorded, so the label stays clean.
- ``rollout.takeover.TakeoverDriver``: a learned system drives, the operator takes over where
  it disagrees (HG-DAgger's gate).
- ``rollout.evaluate.PolicyDriver``: a learned system alone, episodes stepped together so that
  their states go to it as one batch.
"""

from __future__ import annotations

import time
from typing import Protocol, Sequence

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



class EpisodeRun:
    """One episode in progress on its env: what it has recorded, its mode, whether it is over."""

    def __init__(self, task, env, *, seed: int, cameras: tuple[str, ...] = (),
                 camera_size: tuple[int, int] = (128, 128)):
        n, a_dim = task.max_steps, len(task.action_names)
        self.env, self.seed, self.limit = env, seed, n
        self.states = np.empty((n, len(task.state_names)), np.float32)
        self.actions = np.empty((n, a_dim), np.float32)
        self.disturbance = np.zeros((n, a_dim), np.float32)
        """ε of each step, written by the driver before ``act``."""
        self.modes = np.empty(n, np.int64)
        self.cameras, self.camera_size = cameras, camera_size
        self.frames: dict[str, list[np.ndarray]] = {name: [] for name in cameras}
        self.state, _ = env.reset(seed=seed)
        self.first_state, self.first_mode = self.state, task.cycle[0]
        self.mode, self.t, self.still = self.first_mode, 0, 0
        self.success = self.stalled = self.over = False
        self.started = 0.0

    def render(self) -> None:
        for name, frame in self.env.unwrapped.render_cameras(self.cameras, *self.camera_size).items():
            self.frames[name].append(frame)

    def switch(self, new_mode: int, stall_steps: int) -> None:
        """Take the driver's mode for this step, unless the episode ends here standing still:
        ``stall_steps`` steps in a row in which no state component moved by more than
        ``STALL_TOLERANCE`` and the mode did not change (0: never)."""
        if stall_steps:
            t = self.t
            unmoved = t > 0 and new_mode == self.mode and _unmoved(self.states[t - 1], self.state)
            self.still = self.still + 1 if unmoved else 0
            if self.still >= stall_steps:
                self.stalled = self.over = True
                return
        self.mode = new_mode

    def act(self, clean: np.ndarray, *, disturbed: bool = True) -> None:
        """Record ``clean`` and step the env: with this step's ε added (as recorded, so that
        ``action + disturbance`` is exactly what ran) when ``disturbed``, else ``clean`` as given."""
        t = self.t
        self.states[t], self.actions[t], self.modes[t] = self.state, clean, self.mode
        executed = self.actions[t] + self.disturbance[t] if disturbed else clean
        self.state, _, terminated, truncated, _ = self.env.step(executed)
        self.t += 1
        self.success = bool(terminated)
        self.over = bool(terminated or truncated)

    def episode(self, iteration: int, operator, **extra) -> Episode:
        """The recorded steps as an ``Episode`` of ``iteration`` demonstrated by ``operator``."""
        t = self.t
        return Episode(state=self.states[:t], action=self.actions[:t], disturbance=self.disturbance[:t],
                       mode=self.modes[:t], iteration=iteration, operator_kind=operator.kind,
                       operator_id=operator.id, seed=self.seed, success=self.success,
                       duration_s=time.perf_counter() - self.started,
                       images={video_key(name): np.stack(shots) for name, shots in self.frames.items()},
                       **extra)


STALL_TOLERANCE = 1e-4
"""Largest per-step change of every state component (task units) that counts as standing still."""


def _unmoved(before: np.ndarray, after: np.ndarray) -> bool:
    return float(np.abs(after - before).max()) <= STALL_TOLERANCE


class Driver(Protocol):
    """Who acts in the episodes of one ``run_episodes`` call."""

    def begin(self, run: EpisodeRun) -> None:
        """An episode starts (its env just reset)."""

    def modes(self, runs: Sequence[EpisodeRun]) -> list[int]:
        """The mode of this step for each running episode, given its state and previous mode."""

    def act(self, runs: Sequence[EpisodeRun]) -> None:
        """Give each episode's action for this step (``EpisodeRun.act``), ε written before."""

    def done(self) -> bool:
        """Whether the episode that has just stepped ends here (an operator who quits)."""
        return False


def run_episodes(task, envs, driver: Driver, seeds: Sequence[int], *, stall_steps: int = 0,
                 cameras: tuple[str, ...] = (), camera_size: tuple[int, int] = (128, 128)) -> list[EpisodeRun]:
    """The episodes of env ``seeds`` on ``envs`` stepped together: at each control step every
    running episode goes to the driver in one batch, and an env whose episode ends takes the
    next seed. Episodes come out in the order of ``seeds``."""
    finished: list = [None] * len(seeds)
    queue = iter(enumerate(seeds))
    lanes: dict[int, tuple[int, EpisodeRun]] = {}

    def begin(lane: int) -> None:
        for i, seed in queue:
            run = EpisodeRun(task, envs[lane], seed=seed, cameras=cameras, camera_size=camera_size)
            driver.begin(run)
            run.started = time.perf_counter()
            lanes[lane] = (i, run)
            return

    for lane in range(len(envs)):
        begin(lane)
    while lanes:
        running = [run for _, run in lanes.values()]
        if cameras:
            for run in running:
                run.render()
        for run, mode in zip(running, driver.modes(running)):
            run.switch(mode, stall_steps)
        stepping = [run for run in running if not run.over]
        driver.act(stepping)
        for run in stepping:
            if not run.over and driver.done():
                run.over = True
            if run.t >= run.limit:
                run.over = True
        for lane, (i, run) in list(lanes.items()):
            if run.over:
                finished[i] = run
                del lanes[lane]
                begin(lane)
    return finished


class OperatorDriver(Driver):
    """The operator alone: its mode, its manual action with ε from ``disturbance`` (clipped to
    the task's ``disturbance_bound`` where it states one, the disturbed action to the env's
    bounds), the task's automation in automatic modes. ``rng`` drives the operator's and the
    disturbance's randomness."""

    def __init__(self, task, env, operator, disturbance: Disturbance, rng: np.random.Generator):
        self.task, self.operator, self.disturbance, self.rng = task, operator, disturbance, rng
        self.manual = [m.manual for m in task.modes]
        self.low, self.high = env.action_space.low, env.action_space.high

    def begin(self, run: EpisodeRun) -> None:
        self.operator.reset(run.state, rng=self.rng)

    def modes(self, runs: Sequence[EpisodeRun]) -> list[int]:
        return [self.operator.next_mode(run.state, run.mode) for run in runs]

    def act(self, runs: Sequence[EpisodeRun]) -> None:
        for run in runs:
            if self.manual[run.mode]:
                clean = self.operator.act(run.state, run.mode)
                self.disturb(run, clean)
            else:
                clean = self.task.auto_action(run.mode, run.state)
            run.act(clean)

    def disturb(self, run: EpisodeRun, clean: np.ndarray) -> None:
        """ε for the operator's manual ``clean`` action at this step, and the operator told."""
        eps = run.disturbance[run.t]
        if not self.disturbance.is_zero:
            eps[:] = self.disturbance.executed_on(clean, self.rng, self.task.disturbance_bound, self.low, self.high)
        self.operator.executed(eps)

    def done(self) -> bool:
        return self.operator.done()


def run_operator_episode(task, env, operator, *, seed: int, disturbance: Disturbance,
                         rng: np.random.Generator, iteration: int, cameras: tuple[str, ...] = (),
                         camera_size: tuple[int, int] = (128, 128)) -> Episode:
    """One episode of ``operator`` on ``env`` (made by ``task.make_env()``), ``OperatorDriver``.

    ``seed`` seeds the env's reset; ``rng`` drives the operator's and the disturbance's
    randomness. ``cameras`` (of ``task.cameras``) are rendered at ``camera_size`` (width,
    height) as each step begins: frame t shows state t.
    """
    driver = OperatorDriver(task, env, operator, disturbance, rng)
    run, = run_episodes(task, [env], driver, [seed], cameras=cameras, camera_size=camera_size)
    return run.episode(iteration, operator)
