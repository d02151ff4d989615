"""NASA-TLX: the workload a person reports after demonstrating (Hart and Staveland's task load
index, as the paper's user study asks it; Hart 2006, "NASA-TLX; 20 years later").

Six scales, each rated 0 to 100 in steps of 5 (the 21 marks of the paper form); the raw TLX
is their plain mean (no pairwise weighting). Low is good on every scale; on "performance" low
means "perfect", high "failure".

    dipa collect --task reach --iter 1 --episodes 5 --operator human --tlx

asks them once the collection has ended (not when it was interrupted) and stores them in the
dataset's ``meta/dipa.json`` under ``workload``: one entry per collection, with the operator,
the iteration and the number of episodes rated.
"""

from __future__ import annotations

import socket

from dipa_cli.dataset.metadata import utc_now
from dipa_cli.errors import DipaError

SCALES = {
    "mental": ("mental demand", "How mentally demanding was the task?", "very low", "very high"),
    "physical": ("physical demand", "How physically demanding was the task?", "very low", "very high"),
    "temporal": ("temporal demand", "How hurried or rushed was the pace of the task?", "very low", "very high"),
    "performance": ("performance", "How successful were you in accomplishing what you were asked to do?",
                    "perfect", "failure"),
    "effort": ("effort", "How hard did you have to work to accomplish your level of performance?",
               "very low", "very high"),
    "frustration": ("frustration", "How insecure, discouraged, irritated, stressed and annoyed were you?",
                    "very low", "very high"),
}
"""Scale key → (title, question, meaning of 0, meaning of 100)."""
STEP = 5


def check_rating(scale: str, value) -> int:
    """``value`` as a rating of ``scale``: a whole number from 0 to 100 in steps of 5."""
    if isinstance(value, str):
        text = value.strip()
        value = int(text) if text.isdigit() else text
    if type(value) is not int or not 0 <= value <= 100 or value % STEP:
        raise DipaError(f"{SCALES[scale][0]}: give a whole number from 0 to 100 in steps of {STEP} "
                        f"(0, 5, ..., 100), not {value!r}")
    return value


def raw_tlx(ratings: dict[str, int]) -> float:
    """The raw TLX: the mean of the six ratings."""
    return sum(ratings[scale] for scale in SCALES) / len(SCALES)


def workload_entry(operator: dict[str, str], iteration: int, episodes: int, ratings: dict) -> dict:
    """The ``meta/dipa.json`` ``workload`` entry of one collection's ratings (each checked)."""
    if set(ratings) != set(SCALES):
        raise DipaError(f"NASA-TLX needs a rating for each of {', '.join(SCALES)}; got {', '.join(ratings) or 'none'}")
    checked = {scale: check_rating(scale, ratings[scale]) for scale in SCALES}
    return {"operator": dict(operator), "iteration": int(iteration), "episodes": int(episodes), "ratings": checked,
            "raw_tlx": raw_tlx(checked), "host": socket.gethostname(), "created": utc_now()}
