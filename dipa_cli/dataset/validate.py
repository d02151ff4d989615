"""``validate(root)``: every way a dipa dataset can be broken, as a list of problems."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dipa_cli.dataset import layout, sidecar
from dipa_cli.dataset.dataset import column_to_numpy, dipa_features
from dipa_cli.dataset.storage import reading
from dipa_cli.errors import DatasetError

_ARROW_TYPES = {"float32": pa.float32(), "int64": pa.int64(), "float64": pa.float64()}


def _read_parquet(path: Path, problems: list[str]) -> pa.Table | None:
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as err:
        problems.append(f"{path.name} in {path.parent.relative_to(path.parents[2])} cannot be read: "
                        f"{str(err).splitlines()[0]}")
        return None


def _check_column_type(name: str, column: pa.ChunkedArray, feature: dict, problems: list[str], where: str) -> bool:
    want = _ARROW_TYPES.get(feature["dtype"])
    typ = column.type
    if feature["names"] is not None or feature["shape"] != [1]:
        if not (pa.types.is_fixed_size_list(typ) or pa.types.is_list(typ)):
            problems.append(f"{where}: column {name} is {typ}, expected a list of {feature['dtype']}")
            return False
        if typ.value_type != want:
            problems.append(f"{where}: column {name} holds {typ.value_type}, expected {feature['dtype']}")
            return False
        if pa.types.is_fixed_size_list(typ) and typ.list_size != feature["shape"][0]:
            problems.append(f"{where}: column {name} has width {typ.list_size}, expected {feature['shape'][0]}")
            return False
    elif typ != want:
        problems.append(f"{where}: column {name} is {typ}, expected {feature['dtype']}")
        return False
    return True


def validate(root: str | Path) -> list[str]:
    """All problems found in the dataset at ``root`` (empty when it is valid).

    Raises ``DatasetError`` only when ``root`` is not a dipa dataset at all.
    """
    root = Path(root)
    with reading(root):  # one commit's files, never a commit half-landed
        return _problems(root)


def _problems(root: Path) -> list[str]:
    from dipa_cli.dataset.dataset import DipaDataset

    ds = DipaDataset.open(root)  # recovers an interrupted commit; checks what the folder is
    problems: list[str] = []
    problems += [f"meta/dipa.json: {e}" for e in sidecar.schema_errors(ds.meta)]
    info = ds.info
    features = info.get("features", {})
    expected = dipa_features(ds.state_names, ds.action_names)
    for key, want in expected.items():
        have = features.get(key)
        if have is None:
            problems.append(f"meta/info.json: feature {key} is missing")
        elif have.get("dtype") != want["dtype"] or list(have.get("shape", [])) != want["shape"]:
            problems.append(f"meta/info.json: feature {key} is {have.get('dtype')} {have.get('shape')}, "
                            f"expected {want['dtype']} {want['shape']}")
        elif want["names"] is not None and have.get("names") != want["names"]:
            problems.append(f"meta/info.json: feature {key} names differ from meta/dipa.json")
    for required in (layout.STATS, layout.TASKS):
        if not (root / required).exists():
            problems.append(f"{required} is missing")
    if problems:
        return problems

    mode_ids = {m["id"] for m in ds.modes}
    manual = ds.manual_modes
    if sorted(mode_ids) != list(range(len(ds.modes))):
        problems.append("meta/dipa.json: mode ids must be 0..M-1")
    if any(c not in mode_ids for c in ds.cycle):
        problems.append("meta/dipa.json: the cycle names a mode that is not in the mode table")

    episode_rows = []
    for path in layout.parquet_files(root, layout.EPISODES_DIR):
        table = _read_parquet(path, problems)
        if table is not None:
            episode_rows += table.select([c for c in table.column_names if not c.startswith("stats/")]).to_pylist()
    episode_rows.sort(key=lambda r: r["episode_index"])
    if [r["episode_index"] for r in episode_rows] != list(range(len(episode_rows))):
        problems.append("meta/episodes: episode indices are not 0..N-1 without gaps")

    frames = {}  # episode_index -> (first index, length, iteration)
    total = 0
    for path in layout.parquet_files(root, layout.DATA_DIR):
        where = str(path.relative_to(root))
        table = _read_parquet(path, problems)
        if table is None:
            continue
        missing = [k for k in expected if k not in table.column_names]
        if missing:
            problems.append(f"{where}: columns {missing} are missing")
            continue
        if not all(_check_column_type(k, table.column(k), expected[k], problems, where) for k in expected):
            continue
        cols = {k: column_to_numpy(table.column(k), expected[k]["shape"][0] if expected[k]["names"] else None)
                for k in expected}
        for key in (layout.STATE, layout.ACTION, layout.DISTURBANCE):
            if not np.all(np.isfinite(cols[key])):
                problems.append(f"{where}: {key} has NaN or infinite values")
        bad_modes = sorted(set(np.unique(cols[layout.MODE]).tolist()) - mode_ids)
        if bad_modes:
            problems.append(f"{where}: modes {bad_modes} are not in the mode table {sorted(mode_ids)}")
        else:
            auto = ~np.isin(cols[layout.MODE], manual)
            if np.any(cols[layout.DISTURBANCE][auto] != 0):
                problems.append(f"{where}: disturbance is non-zero on automatic steps")
        ep = cols["episode_index"]
        bounds = np.flatnonzero(np.diff(ep)) + 1
        for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, len(ep)]):
            e = int(ep[lo])
            if e in frames:
                problems.append(f"{where}: episode {e} is split or repeated")
                continue
            if not np.array_equal(cols["frame_index"][lo:hi], np.arange(hi - lo)):
                problems.append(f"{where}: episode {e} frame_index is not 0..{hi - lo - 1}")
            if not np.array_equal(cols["index"][lo:hi], np.arange(cols["index"][lo], cols["index"][lo] + hi - lo)):
                problems.append(f"{where}: episode {e} index is not contiguous")
            if len(np.unique(cols[layout.ITERATION][lo:hi])) != 1:
                problems.append(f"{where}: episode {e} mixes iterations")
            if not np.allclose(cols["timestamp"][lo:hi], np.arange(hi - lo) / ds.fps, atol=1e-4):
                problems.append(f"{where}: episode {e} timestamps are not frame_index / fps")
            frames[e] = (int(cols["index"][lo]), hi - lo, int(cols[layout.ITERATION][lo]))
        total += len(ep)

    starts = sorted(frames.values())
    if starts and [s for s, _, _ in starts] != list(np.cumsum([0] + [n for _, n, _ in starts[:-1]])):
        problems.append("data: global frame index is not continuous across episodes")
    for row in episode_rows:
        got = frames.get(row["episode_index"])
        if got is None:
            problems.append(f"episode {row['episode_index']} has no frames in data/")
        elif (got[0], got[0] + got[1]) != (row["dataset_from_index"], row["dataset_to_index"]):
            problems.append(f"episode {row['episode_index']}: meta/episodes range "
                            f"{row['dataset_from_index']}:{row['dataset_to_index']} does not match data/ "
                            f"{got[0]}:{got[0] + got[1]}")
    if len(frames) != len(episode_rows):
        problems.append(f"data/ has {len(frames)} episodes but meta/episodes lists {len(episode_rows)}")
    if (info["total_episodes"], info["total_frames"]) != (len(episode_rows), total):
        problems.append(f"meta/info.json says {info['total_episodes']} episodes / {info['total_frames']} frames, "
                        f"the files hold {len(episode_rows)} / {total}")
    side = {e["episode_index"]: e for e in ds.episodes_meta}
    if sorted(side) != sorted(frames):
        problems.append(f"meta/dipa.json lists {len(side)} episodes, data/ holds {len(frames)}")
    for e, (_, length, iteration) in frames.items():
        entry = side.get(e)
        if entry and (entry["length"], entry["iteration"]) != (length, iteration):
            problems.append(f"episode {e}: meta/dipa.json length/iteration {entry['length']}/{entry['iteration']} "
                            f"differ from data/ {length}/{iteration}")
    sigma_iters = [s["iteration"] for s in ds.sigma_history]
    if sigma_iters != list(range(1, len(sigma_iters) + 1)):
        problems.append(f"meta/dipa.json: Σ history iterations {sigma_iters} are not 1..K")
    for it in {i for _, _, i in frames.values()}:
        if it not in sigma_iters:
            problems.append(f"iteration {it} has episodes but no Σ_{it} in the history")
    return problems


def check_valid(root: str | Path) -> None:
    problems = validate(root)
    if problems:
        more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
        raise DatasetError(f"{root} is not valid: {problems[0]}{more}")


