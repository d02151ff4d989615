"""Takeover under partial automation: gated collection after HG-DAgger, with modes.

The learned system of the previous iteration drives — its mode policy picks the mode, its
action policy acts in manual modes, the task's automation in automatic ones — while the
operator watches. At every step the operator is asked what it would do from the same state and
the same previous mode: its mode (``Operator.next_mode``) and, in a manual mode, its manual
action (``Operator.manual_action``, a pure function of the state), in an automatic mode the
automatic action. The learned system *disagrees* when its mode differs from the operator's, or
when both are in the same manual mode and the actions differ by more than the margin in some
action dimension (``disagrees``). The operator takes over at the first disagreeing step and
drives — deciding the mode and giving its manual action, with ε ~ N(0, Σ_k) added to that
action for a disturbed method — until the learned system has agreed with it on
``handback_steps`` consecutive steps; from the next step the learned system drives again
(``Gate``).

Every step records who acted (``intervention``, True for the operator, as LeRobot's DAgger
rollout strategy names it) and the operator's intended mode and action, so the dataset holds the
operator's label on every visited state; training uses the intervention steps (HG-DAgger).
"""

from __future__ import annotations

import numpy as np

from dipa_cli.dataset.episode import Episode
from dipa_cli.errors import DipaError
from dipa_cli.methods import Takeover
from dipa_cli.rollout.episode import EpisodeRun, OperatorDriver, run_episodes


def disagrees(learned_mode: int, learned_action: np.ndarray, operator_mode: int, operator_action: np.ndarray,
              manual: bool, margin: float) -> bool:
    """Whether the operator would take over: the modes differ, or — in a shared ``manual`` mode —
    some action dimension differs by more than ``margin`` (action units). In a shared
    automatic mode both run the same automation, so only the mode can differ."""
    if learned_mode != operator_mode:
        return True
    return bool(manual and np.max(np.abs(np.asarray(learned_action, np.float64)
                                         - np.asarray(operator_action, np.float64))) > margin)


class Gate:
    """Who acts, step by step: the learned system until a disagreement, then the operator until
    ``handback_steps`` consecutive agreeing steps (which the operator still drives)."""

    def __init__(self, handback_steps: int):
        if handback_steps < 1:
            raise ValueError(f"handback_steps must be ≥ 1, got {handback_steps}")
        self.handback_steps = handback_steps
        self.operator_drives = False
        self.takeovers = 0
        self._agreeing = 0

    def step(self, disagree: bool) -> bool:
        """True when the operator acts on this step, given whether the learned system disagrees
        with it here."""
        if not self.operator_drives:
            if not disagree:
                return False
            self.operator_drives, self._agreeing = True, 0
            self.takeovers += 1
            return True
        self._agreeing = 0 if disagree else self._agreeing + 1
        if self._agreeing >= self.handback_steps:
            self.operator_drives = False
        return True


def check_gate_operator(operator) -> None:
    """Refuse an operator that cannot be asked what it would do at every state (a person, a
    replay): it cannot judge the learned system step by step."""
    from dipa_cli.operators.base import Operator

    if type(operator).manual_action is Operator.manual_action:
        raise DipaError(f"operator {operator.kind!r} cannot say what it would do by hand at a state it is shown; "
                        f"takeover collection needs one that can (the scripted operator)")


class TakeoverDriver(OperatorDriver):
    """``system`` (a ``learning.policy.Policy``) drives with ``operator`` as the gate (see the
    module docstring); ε from ``disturbance`` only on the operator's manual steps. Records, per
    step, who acted and the operator's intended mode and action."""

    def __init__(self, task, env, system, operator, takeover: Takeover, disturbance, rng: np.random.Generator,
                 *, constrained: bool = True):
        super().__init__(task, env, operator, disturbance, rng)
        self.system, self.takeover, self.constrained = system, takeover, constrained

    def begin(self, run: EpisodeRun) -> None:
        super().begin(run)
        n, a_dim = run.limit, run.actions.shape[1]
        self.operator_actions = np.empty((n, a_dim), np.float32)
        self.operator_modes = np.empty(n, np.int64)
        self.intervention = np.zeros(n, bool)
        self.gate = Gate(self.takeover.handback_steps)

    def modes(self, runs) -> list[int]:
        run, = runs
        t, state, manual = run.t, run.state, self.manual
        operator_mode = self.operator.next_mode(state, run.mode)
        operator_action = _operator_action(self.task, self.operator, state, operator_mode)
        learned_mode = self.system.decide_mode(state, run.mode, self.constrained)
        learned_action = (self.system.manual_action(state, learned_mode) if manual[learned_mode]
                          else self.task.auto_action(learned_mode, state))
        self.operator_modes[t], self.operator_actions[t] = operator_mode, operator_action
        if self.gate.step(disagrees(learned_mode, learned_action, operator_mode, operator_action,
                                    manual[learned_mode], self.takeover.margin)):
            self.intervention[t] = True
            self.clean = operator_action
            return [operator_mode]
        self.clean = learned_action
        return [learned_mode]

    def act(self, runs) -> None:
        run, = runs
        if self.intervention[run.t] and self.manual[run.mode]:
            self.disturb(run, self.clean)
        run.act(self.clean)

    def recorded(self, run: EpisodeRun, system_label: str | None) -> dict:
        """The takeover fields of the episode's ``Episode``."""
        t = run.t
        record = {"margin": float(self.takeover.margin), "handback_steps": int(self.takeover.handback_steps),
                  "takeovers": self.gate.takeovers, "system": system_label}
        return {"intervention": self.intervention[:t], "operator_mode": self.operator_modes[:t],
                "operator_action": self.operator_actions[:t], "takeover": record}


def run_takeover_episode(task, env, system, operator, takeover: Takeover, *, seed: int, disturbance,
                         rng: np.random.Generator, iteration: int, constrained: bool = True,
                         system_label: str | None = None, cameras: tuple[str, ...] = (),
                         camera_size: tuple[int, int] = (128, 128)) -> Episode:
    """One episode of ``system`` driving ``env`` with ``operator`` as the gate (``TakeoverDriver``).
    Ends, and renders ``cameras``, as ``run_operator_episode`` does. ``system_label`` names the
    system in the episode's takeover record."""
    driver = TakeoverDriver(task, env, system, operator, takeover, disturbance, rng, constrained=constrained)
    run, = run_episodes(task, [env], driver, [seed], cameras=cameras, camera_size=camera_size)
    return run.episode(iteration, operator, **driver.recorded(run, system_label))


def _operator_action(task, operator, state: np.ndarray, mode: int) -> np.ndarray:
    if not task.is_manual(mode):
        return task.auto_action(mode, state)
    action = operator.manual_action(state, mode)
    if action is None:
        raise DipaError(f"operator {operator.id} could not say what it would do by hand in mode {mode} here; "
                        f"takeover collection needs an answer at every step")
    return np.asarray(action, np.float32)
