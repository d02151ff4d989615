"""The six methods of the paper and two takeover methods, each a declarative row of the
comparison table.

The collection loop reads ``partial_automation``, ``disturbance`` and ``takeover``; training
reads ``action_policy_per_mode``; the Σ update reads ``sigma_mask`` and
``sigma_uses_mode_policy``. Nothing else in dipa branches on a method's name.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from dipa_cli.errors import DipaError

SIGMA_MASK_MEANINGS = {
    "predicted-manual": "steps the mode policy predicts manual, against the operator's manual action in that mode "
                        "(recorded, or asked of the operator) - the paper's estimator, DIPA's",
    "predicted-recorded": "the same steps against the recorded action (on an automatic step, the automatic action)",
    "union-recorded": "steps predicted or demonstrated manual, the learned system's action (automatic where it "
                      "predicts an automatic mode) against the recorded action",
    "demonstrated": "demonstrated manual steps against the recorded action (DIPA(-), S-DIPA(-))",
    "all": "every step against the recorded action (DART)",
}
"""Which steps the Σ estimate averages over and what the learned system's action is compared
with; ``learning.disturbance`` has the formulas."""
SIGMA_MASKS = tuple(SIGMA_MASK_MEANINGS)
LEGACY_SIGMA_MASKS = {"union": "union-recorded", "predicted": "predicted-recorded"}
"""Names Σ masks had in datasets written before ``predicted-manual`` existed."""


OR_DECODING_MEANINGS = {
    "demonstrated-previous": "bound to the cycle from the mode the operator ran at the previous step (stay or "
                             "advance): a prediction can differ from the demonstrated mode only next to a switch",
    "own-previous": "bound to the cycle from the mode policy's own previous prediction along the episode, from "
                    "the cycle's first mode: a wrong mode persists, as when the learned system drives",
    "free": "arg-max of the mode policy over all modes at each state, the paper's literal o^R_t = φ(s_t)",
}
"""How the Σ update decodes o^R_t, the mode the learned mode policy predicts on a recorded step
(``learning.disturbance.predicted_modes_on_data``)."""
OR_DECODINGS = tuple(OR_DECODING_MEANINGS)
DEFAULT_OR_DECODING = "demonstrated-previous"
SIGMA_ESTIMATES = ("in-sample", "held-out")
"""The paper's in-sample Σ, or cross-fitted by episode (``learning.crossfit``)."""


def check_or_decoding(name: str) -> None:
    if name not in OR_DECODINGS:
        raise DipaError(f"unknown o^R decoding {name!r}; choose from {', '.join(OR_DECODINGS)}")


def recorded_or_decoding(provenance: dict) -> str:
    """The o^R decoding a Σ entry's provenance records; entries written before the decodings had
    names record only ``constrained_modes`` (cycle-bound from the demonstrated mode, or free)."""
    name = provenance.get("or_decoding")
    if isinstance(name, str):
        return name
    return DEFAULT_OR_DECODING if provenance.get("constrained_modes", True) else "free"


def canonical_sigma_mask(name: str | None) -> str | None:
    """The current name of a Σ mask recorded in a dataset (old names of ``LEGACY_SIGMA_MASKS``)."""
    return LEGACY_SIGMA_MASKS.get(name, name)


def check_sigma_mask(mask: str) -> None:
    if mask not in SIGMA_MASKS:
        renamed = (f" ({mask!r} is now {LEGACY_SIGMA_MASKS[mask]!r})" if mask in LEGACY_SIGMA_MASKS else "")
        raise DipaError(f"unknown Σ mask {mask!r}{renamed}; choose from {', '.join(SIGMA_MASKS)}")


TAKEOVER_MARGIN = 0.25
"""Default takeover margin: the largest difference, in any action dimension and in the action's
own units (cm and rad per step on pick-and-place, cm per step on reach), between the learned
system's manual action and the operator's that the operator lets pass."""
HANDBACK_STEPS = 5
"""Default hand-back: the operator returns control after this many steps in a row on which the
learned system, asked at every step of the takeover, would have done what the operator did."""


@dataclass(frozen=True)
class Takeover:
    """Gated collection after HG-DAgger: from iteration 2 the learned system of the previous
    iteration drives and the operator takes over where it goes wrong (``rollout.takeover``)."""

    margin: float = TAKEOVER_MARGIN
    """Take over when the learned manual action differs from the operator's by more than this in
    some action dimension (action units), or when the learned mode differs from the operator's."""
    handback_steps: int = HANDBACK_STEPS
    """Hand back after this many consecutive steps of agreement (same mode, action within the
    margin) while the operator drives."""

    def __post_init__(self):
        if not (isinstance(self.margin, (int, float)) and not isinstance(self.margin, bool)
                and 0 <= self.margin < float("inf")):
            raise DipaError(f"the takeover margin must be a number ≥ 0 (action units), got {self.margin!r}")
        if type(self.handback_steps) is not int or self.handback_steps < 1:
            raise DipaError(f"the hand-back steps must be a whole number ≥ 1, got {self.handback_steps!r}")


@dataclass(frozen=True)
class Method:
    name: str
    summary: str
    partial_automation: bool
    """Learn a mode-switching policy over the task's modes; without it one policy does all."""
    disturbance: bool
    """Inject ε ~ N(0, Σ_k) into manual actions while collecting, and re-estimate Σ."""
    sigma_mask: str | None
    """Which steps the Σ estimate averages over (see ``SIGMA_MASKS``); None without disturbance."""
    sigma_uses_mode_policy: bool
    """Compare with what the learned *system* does (mode policy included): the network of the
    predicted mode, and under the ``*-recorded`` masks the automatic action where it predicts an
    automatic mode."""
    action_policy_per_mode: bool
    """One action network per manual mode instead of one shared network."""
    takeover: Takeover | None = None
    """Collect iterations 2.. by takeover (the learned system drives, the operator corrects);
    training then uses the steps the operator acted on (``intervention``). None: the operator
    demonstrates every episode."""

    def with_mask(self, mask: str | None) -> "Method":
        if mask is None or mask == self.sigma_mask:
            return self
        if not self.disturbance:
            raise DipaError(f"method {self.name!r} injects no disturbance; a Σ mask does not apply")
        check_sigma_mask(mask)
        return replace(self, sigma_mask=mask)


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("dipa", "DIPA: PA, Σ from the action policy's deviation from the operator's manual action "
               "where the mode policy predicts manual (the paper's)",
               partial_automation=True, disturbance=True, sigma_mask="predicted-manual",
               sigma_uses_mode_policy=True, action_policy_per_mode=False),
        Method("dipa-minus", "DIPA(-): PA, Σ from action errors on demonstrated manual steps only",
               partial_automation=True, disturbance=True, sigma_mask="demonstrated",
               sigma_uses_mode_policy=False, action_policy_per_mode=False),
        Method("s-dipa-minus", "S-DIPA(-): as DIPA(-) with one action policy per manual mode",
               partial_automation=True, disturbance=True, sigma_mask="demonstrated",
               sigma_uses_mode_policy=False, action_policy_per_mode=True),
        Method("bcpa", "BCPA: behaviour cloning under PA, no disturbance",
               partial_automation=True, disturbance=False, sigma_mask=None,
               sigma_uses_mode_policy=False, action_policy_per_mode=False),
        Method("dart", "DART: no PA, one policy, Σ from its errors on every step",
               partial_automation=False, disturbance=True, sigma_mask="all",
               sigma_uses_mode_policy=False, action_policy_per_mode=False),
        Method("bc", "BC: no PA, one policy, no disturbance",
               partial_automation=False, disturbance=False, sigma_mask=None,
               sigma_uses_mode_policy=False, action_policy_per_mode=False),
        Method("hg-dipa", "HG-DIPA: PA; from iteration 2 the learned system drives and the operator takes over "
               "where its mode or manual action departs from the operator's, no disturbance",
               partial_automation=True, disturbance=False, sigma_mask=None,
               sigma_uses_mode_policy=False, action_policy_per_mode=False, takeover=Takeover()),
        Method("hg-dipa-disturbed", "HG-DIPA with DIPA's disturbance: takeover as hg-dipa, ε ~ N(0, Σ_k) on the "
               "operator's manual actions during takeovers, Σ by DIPA's estimator",
               partial_automation=True, disturbance=True, sigma_mask="predicted-manual",
               sigma_uses_mode_policy=True, action_policy_per_mode=False, takeover=Takeover()),
    )
}


def get_method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise DipaError(f"unknown method {name!r}; choose from {', '.join(METHODS)}") from None
