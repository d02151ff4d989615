"""The rules a dipa dataset obeys, each stated once.

The writer checks an episode against them before anything is written (``writer``), the reader
checks every data file against them before a command uses what it read (``reader``: collect
before appending, train, update-disturbance, export-mcap, merge), and ``validate`` reports
what breaks them. Each function returns problems as strings, never raises: a reader turns the
first into a one-line ``DatasetError``, ``validate`` lists them all.

- the mode table: ids 0..M-1 in order, distinct names, a manual mode; the cycle distinct modes
  of the table (``mode_table_problems``);
- the environment state names: state names in their order, one left for the robot;
- columns of the declared dtype and width, without missing values (``column_problems``);
- finite states, actions and disturbances; modes in the mode table; zero disturbance on
  automatic steps; in a takeover dataset, the operator's intent equal to what ran on
  intervention steps and zero disturbance where the learned system acted (``frame_problems``);
- episode indices 0..N-1, one iteration per episode, the iteration ``meta/dipa.json`` records
  for it, and at least 1 (``episode_problems``);
- who and what recorded it: a task name and operator kinds that are plain names, operator ids
  of printable text and bounded length (``provenance_problems``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from dipa_cli import limits
from dipa_cli.dataset import layout
from dipa_cli.dataset.episode import OPERATOR_KIND

_ARROW_TYPES = {"float32": pa.float32(), "int64": pa.int64(), "float64": pa.float64(), "bool": pa.bool_()}
FINITE = (layout.STATE, layout.ENVIRONMENT_STATE, layout.ACTION, layout.DISTURBANCE, layout.OPERATOR_ACTION)


# The layout -----------------------------------------------------------------------------------

TASK_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
"""A task name as an entry point names a task: it is also part of default folder names."""
MAX_OPERATOR_ID_CHARS = 512
"""Ids dipa derives hold a file name (``mcap:<recording>``, ``lerobot:<folder>``): up to 255 bytes and a prefix."""


def provenance_problems(*, task_name=None, operator_kind=None, operator_id=None) -> list[str]:
    """What is wrong with a task name, an operator kind or an operator id about to be recorded in
    a dataset, or read from one (None: not checked)."""
    def shown(value) -> str:
        return repr(value if not isinstance(value, str) or len(value) <= 40 else value[:40] + "…")

    problems = []
    if task_name is not None and not (isinstance(task_name, str) and TASK_NAME.fullmatch(task_name)):
        problems.append(f"the task name {shown(task_name)} is not a plain name ({TASK_NAME.pattern})")
    if operator_kind is not None and not (isinstance(operator_kind, str) and OPERATOR_KIND.fullmatch(operator_kind)):
        problems.append(f"the operator kind {shown(operator_kind)} is not a plain name ({OPERATOR_KIND.pattern})")
    if operator_id is not None and not (isinstance(operator_id, str) and operator_id.isprintable()
                                        and 1 <= len(operator_id) <= MAX_OPERATOR_ID_CHARS):
        problems.append(f"the operator id {shown(operator_id)} is not 1 to {MAX_OPERATOR_ID_CHARS} printable "
                        f"characters (no newline or other control character)")
    return problems


def mode_table_problems(modes, cycle) -> list[str]:
    """What is wrong with a mode table and its cycle (ids 0..M-1 in order, at least one manual
    mode, a cycle of distinct modes of the table)."""
    if not (isinstance(modes, list) and modes and all(
            isinstance(m, dict) and type(m.get("id")) is int and isinstance(m.get("name"), str) and m["name"]
            and type(m.get("manual")) is bool for m in modes)):
        return ["the mode table must be a non-empty list of {id: integer, name: non-empty string, manual: boolean}"]
    problems = []
    if len(modes) > limits.MAX_MODES:
        problems.append(f"the mode table has {len(modes)} modes, more than {limits.MAX_MODES}")
    if [m["id"] for m in modes] != list(range(len(modes))):
        problems.append("mode ids must be 0..M-1, in order")
    if len({m["name"] for m in modes}) != len(modes):
        problems.append("two modes have the same name")
    if not any(m["manual"] for m in modes):
        problems.append("no mode is manual: an operator's demonstrations need at least one")
    if not (isinstance(cycle, list) and cycle and all(type(c) is int for c in cycle)):
        problems.append("the cycle must be a non-empty list of mode ids")
    elif any(c not in {m["id"] for m in modes} for c in cycle):
        problems.append("the cycle names a mode that is not in the mode table")
    elif len(set(cycle)) != len(cycle):
        problems.append("the cycle names a mode twice")
    return problems


def environment_names_problems(state_names, environment_names) -> list[str]:
    """The environment state names must be some of the state names, in their order, and leave
    at least one for the robot's own state."""
    if not (isinstance(environment_names, list) and all(isinstance(n, str) for n in environment_names)):
        return ["the environment state names must be a list of strings"]
    wanted = set(environment_names)
    if [n for n in state_names if n in wanted] != environment_names:
        return ["the environment state names must be state names, each once, in the state's order"]
    if len(environment_names) == len(state_names):
        return ["every state name is an environment state name; observation.state needs at least one"]
    return []


# Frames ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FrameRules:
    """What the frames of one dataset must be, from its metadata."""

    features: dict
    """The per-frame features a dipa dataset of this layout has (``layout.dipa_features``)."""
    mode_ids: frozenset
    manual_modes: tuple
    takeover: bool
    num_episodes: int
    """Episodes ``meta/info.json`` counts: the episode indices are 0..N-1."""
    iterations: dict | None
    """Episode index → the iteration ``meta/dipa.json`` records for it; None while the sidecar
    is being rebuilt from the data (``adopt``)."""

    @classmethod
    def of(cls, metadata, *, recorded: bool = True) -> "FrameRules":
        return cls(features=layout.dipa_features(metadata.state_names, metadata.action_names,
                                                 metadata.environment_state_names, metadata.has_takeover),
                   mode_ids=frozenset(m["id"] for m in metadata.modes), manual_modes=tuple(metadata.manual_modes),
                   takeover=metadata.has_takeover, num_episodes=metadata.num_episodes,
                   iterations={e["episode_index"]: e["iteration"] for e in metadata.episodes_meta} if recorded
                   else None)

    def width(self, key: str) -> int | None:
        """A vector feature's width, None for a scalar."""
        feature = self.features[key]
        return feature["shape"][0] if feature["names"] is not None else None


def column_problems(table: pa.Table, features: dict, where: str) -> list[str]:
    """Each of ``features`` a column of ``table`` of its declared dtype and width (fixed-size
    lists as dipa writes them, or lists with every row that wide, as LeRobot's merge writes
    them), without missing values."""
    problems = []
    missing = [k for k in features if k not in table.column_names]
    if missing:
        return [f"{where}: columns {missing} are missing"]
    for name, feature in features.items():
        column, want = table.column(name), _ARROW_TYPES.get(feature["dtype"])
        typ = column.type
        if column.null_count:
            problems.append(f"{where}: column {name} has {column.null_count} missing values")
        elif feature["names"] is not None or feature["shape"] != [1]:
            width = feature["shape"][0]
            if not (pa.types.is_fixed_size_list(typ) or pa.types.is_list(typ)):
                problems.append(f"{where}: column {name} is {typ}, expected a list of {feature['dtype']}")
            elif typ.value_type != want:
                problems.append(f"{where}: column {name} holds {typ.value_type}, expected {feature['dtype']}")
            elif pa.types.is_fixed_size_list(typ) and typ.list_size != width:
                problems.append(f"{where}: column {name} has width {typ.list_size}, expected {width}")
            elif pa.types.is_list(typ) and len(column) and pc.min_max(pc.list_value_length(column)).as_py() != {
                    "min": width, "max": width}:
                problems.append(f"{where}: column {name} has rows that are not {width} wide")
        elif typ != want:
            problems.append(f"{where}: column {name} is {typ}, expected {feature['dtype']}")
    return problems


def frame_problems(cols: dict[str, np.ndarray], rules: FrameRules, where: str) -> list[str]:
    """Finite values, modes of the mode table, zero disturbance on automatic steps, and who
    acted consistent with what ran (a takeover dataset's columns)."""
    problems = finite_problems(cols, where)
    mode, disturbance = cols[layout.MODE], cols[layout.DISTURBANCE]
    bad = sorted(set(np.unique(mode).tolist()) - rules.mode_ids)
    if bad:
        problems.append(f"{where}: modes {bad} are not in the mode table {sorted(rules.mode_ids)}")
    elif np.any(disturbance[~np.isin(mode, rules.manual_modes)] != 0):
        problems.append(f"{where}: disturbance is non-zero on automatic steps")
    if not rules.takeover:
        return problems
    acted = cols[layout.INTERVENTION].astype(bool)
    if np.any(cols[layout.OPERATOR_ACTION][acted] != cols[layout.ACTION][acted]):
        problems.append(f"{where}: on intervention steps {layout.OPERATOR_ACTION} differs from {layout.ACTION}")
    bad = sorted(set(np.unique(cols[layout.OPERATOR_MODE]).tolist()) - rules.mode_ids)
    if bad:
        problems.append(f"{where}: operator modes {bad} are not in the mode table {sorted(rules.mode_ids)}")
    elif np.any(cols[layout.OPERATOR_MODE][acted] != mode[acted]):
        problems.append(f"{where}: on intervention steps {layout.OPERATOR_MODE} differs from {layout.MODE}")
    if np.any(disturbance[~acted] != 0):
        problems.append(f"{where}: disturbance is non-zero on steps a learned system acted on")
    return problems


def finite_problems(cols: dict[str, np.ndarray], where: str) -> list[str]:
    """States, actions and disturbances must be finite numbers."""
    return [f"{where}: {key} has NaN or infinite values"
            for key in FINITE if key in cols and not np.all(np.isfinite(cols[key]))]


def episode_bounds(episode_index: np.ndarray) -> list[tuple[int, int]]:
    """(first, end) rows of each run of one episode index."""
    bounds = np.flatnonzero(np.diff(episode_index)) + 1
    return list(zip(np.r_[0, bounds].tolist(), np.r_[bounds, len(episode_index)].tolist()))


def episode_problems(cols: dict[str, np.ndarray], rules: FrameRules, where: str) -> list[str]:
    """Each episode's index one of 0..N-1 that ``meta/dipa.json`` lists, and its steps of one
    iteration, the one recorded there, at least 1."""
    problems = []
    index, iteration = cols["episode_index"], cols[layout.ITERATION]
    for lo, hi in episode_bounds(index):
        e, k = int(index[lo]), int(iteration[lo])
        recorded = None if rules.iterations is None else rules.iterations.get(e)
        if not 0 <= e < rules.num_episodes or (rules.iterations is not None and recorded is None):
            problems.append(f"{where}: episode_index {e} is not an episode of the dataset "
                            f"(0..{rules.num_episodes - 1} in meta/info.json and meta/dipa.json)")
        elif np.any(iteration[lo:hi] != k):
            problems.append(f"{where}: episode {e} mixes iterations")
        elif recorded is not None and k != recorded:
            problems.append(f"{where}: episode {e} is of iteration {k}, meta/dipa.json records {recorded}")
        elif k < 1:
            problems.append(f"{where}: episode {e} has iteration {k}, not ≥ 1")
    return problems
