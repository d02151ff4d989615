"""``merge``: the episodes of two datasets of the same task configuration, in a new dataset.

Typical use: two machines or two operators collected the same iteration(s). The new dataset
holds A's episodes, then B's, renumbered; each keeps its ``meta/dipa.json`` entry (operator,
seed, host, time, burden figures) plus ``origin`` (source folder and former index). Σ
histories must agree on every iteration both have; the merged history is their union. The
NASA-TLX ratings (``workload``) of both are kept, A's first.
Camera streams are carried as they are: each source video file is copied once, and each
episode plays from its copy over the same span (no re-encoding, no loss). Checkpoints and
evaluations under ``dipa/`` are not carried over: they were trained on
neither dataset's full data.

The new folder is built under a temporary name beside ``out`` and renamed into place at the
end, so a refused or interrupted merge leaves no ``out`` at all.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from dipa_cli.dataset import layout
from dipa_cli.dataset.dataset import DipaDataset
from dipa_cli.dataset.storage import new_folder
from dipa_cli.dataset.validate import check_valid
from dipa_cli.errors import DatasetError

# Where and when an entry was recorded says nothing about the Σ that was used.
_SIGMA_BOOKKEEPING = ("created", "host")


def _describe(value) -> str:
    return json.dumps(value, sort_keys=True)


def _without_bookkeeping(entry: dict) -> dict:
    return {**entry, "provenance": {k: v for k, v in entry["provenance"].items() if k not in _SIGMA_BOOKKEEPING}}


def _same_sigma(a: dict, b: dict) -> bool:
    return _without_bookkeeping(a) == _without_bookkeeping(b)


def configuration_conflicts(a: DipaDataset, b: DipaDataset) -> list[str]:
    """Every way ``a`` and ``b`` were not recorded for the same task configuration."""
    conflicts = []
    for what, get in (("task", lambda d: d.task_name), ("task configuration", lambda d: d.task_config),
                      ("method", lambda d: d.method), ("mode table", lambda d: d.modes),
                      ("mode cycle", lambda d: d.cycle), ("state names", lambda d: d.state_names),
                      ("environment state names", lambda d: d.environment_state_names),
                      ("action names", lambda d: d.action_names), ("fps", lambda d: d.fps),
                      ("task string", lambda d: d.task_string()), ("cameras", _cameras),
                      ("camera codec", lambda d: d.camera_codec)):
        if get(a) != get(b):
            conflicts.append(f"the {what} differs ({_describe(get(a))} vs {_describe(get(b))})")
    return conflicts


def _cameras(ds: DipaDataset) -> dict[str, tuple[int, int]]:
    """Camera name → (height, width) of the dataset's video features."""
    return {key[len(layout.IMAGES):]: ds.camera_shape(key)[:2] for key in ds.video_keys}


def merged_sigma_history(*datasets: DipaDataset) -> list[dict]:
    """The union of the datasets' Σ histories (the first one's entry where they agree);
    refuses when a common iteration has different entries."""
    merged: dict[int, tuple[DipaDataset, dict]] = {}
    for theirs in datasets:
        for entry in theirs.sigma_history:
            k = entry["iteration"]
            first, ours = merged.setdefault(k, (theirs, entry))
            if not _same_sigma(ours, entry):
                raise DatasetError(f"cannot merge {first.root} and {theirs.root}: their Σ_{k} entries differ "
                                   f"({_describe(ours['sigma'])} vs {_describe(entry['sigma'])}); the episodes "
                                   f"of iteration {k} were collected under different disturbances")
    return [merged[k][1] for k in sorted(merged)]


def merge_datasets(a_root: str | Path, b_root: str | Path, out: str | Path) -> DipaDataset:
    """Write the merge of ``a_root`` and ``b_root`` to the new folder ``out``; returns it read-only."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DatasetError(f"{out} already exists; merge writes a new dataset")
    a, b = DipaDataset.open(a_root), DipaDataset.open(b_root)
    if a.root.resolve() == b.root.resolve():
        raise DatasetError(f"{a.root} and {b.root} are the same dataset")
    for source in (a, b):
        if out.resolve().is_relative_to(source.root.resolve()):
            raise DatasetError(f"{out} is inside {source.root}; merge writes a new dataset beside its sources")
        check_valid(source.root)  # a merge must not carry over what validate rejects
    conflicts = configuration_conflicts(a, b)
    if conflicts:
        more = f" (and {len(conflicts) - 1} more differences)" if len(conflicts) > 1 else ""
        raise DatasetError(f"cannot merge {a.root} and {b.root}: {conflicts[0]}{more}")
    history = merged_sigma_history(a, b)
    episodes, provenance = [], []
    for source in (a, b):
        entries = {e["episode_index"]: e for e in source.episodes_meta}
        for ep in source.iter_episodes():
            entry = entries[ep.index]
            origin = entry.get("origin") or {"dataset": str(source.root.resolve()), "episode_index": ep.index}
            episodes.append(ep)
            provenance.append({**entry, "origin": origin})

    spec = dataclasses.replace(a.spec, takeover=a.has_takeover or b.has_takeover)
    with new_folder(out) as staging:
        with DipaDataset.create(staging, spec, task_string=a.task_string(), sigma_history=history,
                                cameras=_cameras(a)) as merged:
            merged.append_episodes(episodes, provenance=provenance)
            if a.workload or b.workload:
                merged.record_workload(a.workload + b.workload)
    return DipaDataset.open(out)
