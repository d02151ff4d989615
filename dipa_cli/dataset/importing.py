"""Bring a plain LeRobot v3.0 dataset (no ``mode``/``iteration``) into dipa's format.

Without mode labels the only honest labelling is one manual mode covering every step:
the result is the no-partial-automation setting (what DART and BC learn from), iteration 1,
zero disturbance.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dipa_cli.dataset import layout
from dipa_cli.dataset.dataset import DatasetSpec, DipaDataset, column_to_numpy, read_parquet
from dipa_cli.dataset.episode import Episode
from dipa_cli.errors import DatasetError


def import_lerobot(source: str | Path, out: str | Path, *, mode_name: str = "manual",
                   task_name: str | None = None) -> DipaDataset:
    source, out = Path(source), Path(out)
    info_path = source / layout.INFO
    if not info_path.exists():
        raise DatasetError(f"{source} is not a LeRobot dataset (no meta/info.json)")
    info = json.loads(info_path.read_text())
    if info.get("codebase_version") != layout.CODEBASE_VERSION:
        raise DatasetError(f"{source} is a LeRobot {info.get('codebase_version')} dataset; import reads v3.0")
    features = info.get("features", {})
    for key in (layout.STATE, layout.ACTION):
        if key not in features or len(features[key].get("shape", [])) != 1:
            raise DatasetError(f"{source} has no vector feature {key}; dipa needs a state and an action vector")
    state_dim, action_dim = features[layout.STATE]["shape"][0], features[layout.ACTION]["shape"][0]
    names = lambda key, n, prefix: list(features[key].get("names") or [f"{prefix}{i}" for i in range(n)])  # noqa: E731
    spec = DatasetSpec(task_name=task_name or "imported",
                       task_config={"source": str(source.resolve()), "labelling": "single manual mode"},
                       modes=[{"id": 0, "name": mode_name, "manual": True}], cycle=[0],
                       state_names=names(layout.STATE, state_dim, "state_"),
                       action_names=names(layout.ACTION, action_dim, "action_"), fps=int(info["fps"]))
    episodes = []
    for path in layout.parquet_files(source, layout.DATA_DIR):
        table = read_parquet(path, columns=[layout.STATE, layout.ACTION, "episode_index"])
        ep_index = column_to_numpy(table.column("episode_index"), None)
        state = column_to_numpy(table.column(layout.STATE), state_dim)
        action = column_to_numpy(table.column(layout.ACTION), action_dim)
        bounds = np.flatnonzero(np.diff(ep_index)) + 1
        for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, len(ep_index)]):
            episodes.append(Episode(state=state[lo:hi], action=action[lo:hi], disturbance=np.zeros((hi - lo, action_dim)),
                                    mode=np.zeros(hi - lo, np.int64), iteration=1, operator_kind="imported",
                                    operator_id=f"lerobot:{source.name}", success=False))
    if not episodes:
        raise DatasetError(f"{source} holds no frames")
    ds = DipaDataset.create(out, spec)
    try:
        ds.append_episodes(episodes)
    finally:
        ds.close()
    return DipaDataset.open(out)
