"""``adopt``: make a folder edited by LeRobot's own tools (``lerobot-edit-dataset`` merge,
delete_episodes, split, remove_feature, recompute_stats) a valid dipa dataset again, in place.

LeRobot's tools keep dipa's per-step columns (state, action, disturbance, mode, iteration)
but most drop ``meta/dipa.json`` and the manifest; those that copy the folder keep both, and
the manifest then no longer matches what the tool rewrote. Two ways back:

- with the datasets the folder was made from (``sources``), ``meta/dipa.json`` is rebuilt:
  the task, its configuration, the method, the mode table and the names from the sources
  (which must agree, as for a merge), the Σ history as their union, and each episode's entry
  (operator, seed, success, duration, host, time) from the source episode with the same
  steps — found by the content of its columns, since the tools renumber episodes — with
  ``origin`` naming that source episode;
- without sources, the folder's own ``meta/dipa.json`` is kept as it is (a tool that only
  rewrote statistics or tasks).

Either way the folder must then pass ``validate`` with that sidecar, and only then are the
sidecar and the manifest of ``data/``, ``meta/`` and ``videos/`` written, in one commit; a
refused adopt changes nothing. Camera streams are the tools' own work: they copy, cut or
drop the video files along with the episodes, and validate checks what they left (spans,
frame sizes, durations, statistics). Data files whose vector columns LeRobot wrote as variable-length lists (its
merge does) are rewritten in the same commit with dipa's fixed-width lists, the same values:
dipa's reader and writer take only those. What cannot be recovered: for an episode found in no source, who recorded it,
its seed, its success, its duration and when it was recorded (it gets operator ``imported`` /
``unknown``, seed null, success false); a removed dipa column (adopt refuses); Σ of an
iteration no source has (validation refuses); checkpoints and evaluations under ``dipa/``,
which the tools do not copy.
"""

from __future__ import annotations

import hashlib
from collections import defaultdict, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa

from dipa_cli.convert.merge import configuration_conflicts, merged_sigma_history
from dipa_cli.dataset import layout, paths, sidecar
from dipa_cli.dataset.dataset import DipaDataset
from dipa_cli.dataset.episode import Episode
from dipa_cli.dataset.io_utils import read_parquet, write_data_file
from dipa_cli.dataset.layout import state_split
from dipa_cli.dataset.reader import DatasetReader
from dipa_cli.dataset.storage import Transaction, WriterLock, dumps_json, roll_forward
from dipa_cli.dataset.validate import check_valid, validate
from dipa_cli.errors import DatasetError


@dataclass
class AdoptReport:
    episodes: int
    rebuilt: bool
    """Whether ``meta/dipa.json`` was rebuilt from sources (False: the folder's own was kept)."""
    unmatched: list[int] = field(default_factory=list)
    """Episodes found in no source: their provenance is unknown."""


def fingerprint(ep: Episode) -> str:
    """What identifies an episode's steps across LeRobot's edits, which copy the values of the
    columns but renumber episodes and frames."""
    digest = hashlib.sha256(np.asarray([ep.iteration, len(ep)], np.int64).tobytes())
    for values in (ep.state, ep.action, ep.disturbance, ep.mode):
        digest.update(np.ascontiguousarray(values).tobytes())
    return digest.hexdigest()


def _check_edited_folder(root: Path) -> None:
    """What ``check_is_dipa_dataset`` checks, but for ``meta/dipa.json``: a LeRobot v3.0 folder
    without links that still has every dipa column."""
    if not root.is_dir():
        raise DatasetError(f"{root} is not a folder" if root.exists() else f"{root} does not exist")
    paths.check_no_links_under(root)
    if not (root / layout.INFO).exists():
        raise DatasetError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    info = paths.read_json(root / layout.INFO)
    if not isinstance(info, dict) or info.get("codebase_version") != layout.CODEBASE_VERSION:
        version = info.get("codebase_version") if isinstance(info, dict) else None
        raise DatasetError(f"{root} is a LeRobot {version or 'unknown-version'} dataset; dipa reads "
                           f"{layout.CODEBASE_VERSION}")
    features = info.get("features")
    if not isinstance(features, dict):
        raise DatasetError(f"{root / layout.INFO} has no features table")
    # the environment state is a dipa column only for tasks that name one: validate checks it against the sidecar
    missing = [key for key in layout.DIPA_FEATURES if key not in features and key != layout.ENVIRONMENT_STATE]
    if missing:
        raise DatasetError(f"{root} has no {', '.join(missing)} feature (removed by an edit?); adopt cannot restore "
                           f"a dipa column: edit the dataset again keeping it, or bring the rest in as a new "
                           f"dataset with `dipa dataset import-lerobot`")


def _open_sources(sources: Sequence[Path]) -> list[DipaDataset]:
    opened = []
    for source in sources:
        check_valid(source)  # nothing is carried over from what validate rejects
        opened.append(DipaDataset.open(source))
    for other in opened[1:]:
        conflicts = configuration_conflicts(opened[0], other)
        if conflicts:
            more = f" (and {len(conflicts) - 1} more differences)" if len(conflicts) > 1 else ""
            raise DatasetError(f"the sources {opened[0].root} and {other.root} were not recorded for the same task "
                               f"configuration: {conflicts[0]}{more}")
    return opened


def _rebuilt_sidecar(root: Path, sources: list[DipaDataset]) -> tuple[dict, list[int]]:
    """``meta/dipa.json`` for the episodes in ``root``'s data, from the sources; and the
    episodes found in none of them."""
    first = sources[0]
    meta = {**first.meta, "sigma_history": merged_sigma_history(*sources), "episodes": []}
    by_steps: dict[str, deque] = defaultdict(deque)
    for source in sources:
        entries = {e["episode_index"]: e for e in source.episodes_meta}
        for ep in source.iter_episodes():
            entry = entries[ep.index]
            origin = entry.get("origin") or {"dataset": str(source.root.resolve()), "episode_index": ep.index}
            by_steps[fingerprint(ep)].append({**entry, "origin": origin})
    # the data read with the sources' layout: columns of other widths or types are refused here
    reader = DipaDataset(root, paths.read_json(root / layout.INFO), meta, None)
    entries, unmatched = [], []
    try:
        for ep in DatasetReader(reader, locked=False, recorded=False).iter_episodes():
            matches = by_steps.get(fingerprint(ep))
            if matches:
                entries.append({**matches.popleft(), "episode_index": ep.index})
            else:
                entries.append(reader.sidecar_entry(ep, ep.index))
                unmatched.append(ep.index)
    except DatasetError as err:
        raise DatasetError(f"{root} cannot be adopted: {err}; nothing was changed") from None
    meta["episodes"] = sorted(entries, key=lambda e: e["episode_index"])
    return meta, unmatched


def _with_fixed_widths(table: pa.Table, widths: dict[str, int]) -> pa.Table | None:
    """``table`` with the vector columns ``widths`` as fixed-width lists, or None when they
    are already (validate has checked every row has the width)."""
    changed = False
    for name, width in widths.items():
        typ = table.schema.field(name).type
        if not pa.types.is_fixed_size_list(typ):
            index = table.schema.get_field_index(name)
            table = table.set_column(index, name, table.column(name).cast(pa.list_(typ.value_type, width)))
            changed = True
    return table.replace_schema_metadata(None) if changed else None


def _stage_fixed_widths(tx: Transaction, root: Path, meta: dict) -> None:
    robot, environment = state_split(meta["state_names"], meta.get("environment_state_names", []))
    widths = {layout.STATE: len(robot), layout.ACTION: len(meta["action_names"]),
              layout.DISTURBANCE: len(meta["action_names"])}
    if len(environment):
        widths[layout.ENVIRONMENT_STATE] = len(environment)
    for path in layout.parquet_files(root, layout.DATA_DIR):
        fixed = _with_fixed_widths(read_parquet(path), widths)
        if fixed is not None:
            write_data_file(fixed, tx.stage_path(path.relative_to(root)))


def adopt(root: str | Path, sources: Sequence[str | Path] = ()) -> AdoptReport:
    """Make the LeRobot-edited folder ``root`` a valid dipa dataset again (see the module
    docstring); ``sources``: the dipa datasets it was made from."""
    root = Path(root)
    _check_edited_folder(root)
    sources = [Path(s) for s in sources]
    for source in sources:
        if source.resolve() == root.resolve():
            raise DatasetError(f"{root} is the folder being adopted; --from names the datasets it was made from")
    opened = _open_sources(sources)
    lock = WriterLock(root)
    lock.acquire()
    try:
        roll_forward(root)
        if opened:
            meta, unmatched = _rebuilt_sidecar(root, opened)
        elif (root / layout.SIDECAR).exists():
            meta, unmatched = sidecar.load_sidecar(root), []
        else:
            raise DatasetError(f"{root} has no meta/dipa.json (LeRobot's editing tools drop it); name the dipa "
                               f"datasets it was made from with --from SRC to rebuild it")
        problems = validate(root, meta=meta)
        if problems:
            more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
            advice = "" if opened else "; to rebuild meta/dipa.json, name the datasets it was made from with --from"
            raise DatasetError(f"{root} cannot be adopted: {problems[0]}{more}{advice}; nothing was changed")
        tx = Transaction(root, reseal=True)
        try:
            _stage_fixed_widths(tx, root, meta)
            tx.stage_bytes(layout.SIDECAR, dumps_json(meta, indent=None))
        except BaseException:
            tx.abort()
            raise
        tx.commit()
    finally:
        lock.release()
    return AdoptReport(episodes=len(meta["episodes"]), rebuilt=bool(opened), unmatched=unmatched)
