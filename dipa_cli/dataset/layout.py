"""Paths and feature keys of a dipa dataset: a LeRobot v3.0 folder plus ``meta/dipa.json``.

```
root/
├── data/chunk-000/file-000.parquet        per-step frames (LeRobot v3.0)
├── meta/info.json                         features, fps, totals (LeRobot)
├── meta/stats.json                        aggregate feature statistics (LeRobot)
├── meta/tasks.parquet                     task strings (LeRobot)
├── meta/episodes/chunk-000/file-000.parquet  episode index and per-episode stats (LeRobot)
├── meta/dipa.json                         DIPA metadata: task config, modes, Σ history, provenance
├── meta/manifest.json                     size and sha256 of every file (see ``manifest``)
├── videos/observation.images.<camera>/chunk-000/file-000.mp4   camera streams, if recorded (LeRobot)
└── dipa/                                  checkpoints, evaluations (ignored by LeRobot)
```
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Sequence

import numpy as np

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000

STATE = "observation.state"
"""The robot's own state (the task's ``robot_state_names``)."""
ENVIRONMENT_STATE = "observation.environment_state"
"""The scene and the task's progress (the task's ``environment_state_names``); absent when the
task declares none."""
ACTION = "action"
DISTURBANCE = "disturbance"
MODE = "mode"
ITERATION = "iteration"
DIPA_FEATURES = (STATE, ENVIRONMENT_STATE, ACTION, DISTURBANCE, MODE, ITERATION)
INTERVENTION = "intervention"
"""True where the operator acted, False where a learned system did (LeRobot's DAgger rollout
strategy records its corrections under this name, bool of shape (1,))."""
OPERATOR_MODE = "operator.mode"
OPERATOR_ACTION = "operator.action"
TAKEOVER_FEATURES = (INTERVENTION, OPERATOR_MODE, OPERATOR_ACTION)
"""The features of a dataset collected by takeover: who acted, and the operator's intended mode
and clean action on every step. Datasets without them were demonstrated by the operator alone."""
IMAGES = "observation.images."
"""Prefix of the camera streams' feature keys: ``observation.images.<camera>``."""
LEROBOT_DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")

INFO = Path("meta/info.json")
STATS = Path("meta/stats.json")
TASKS = Path("meta/tasks.parquet")
SIDECAR = Path("meta/dipa.json")
MANIFEST = Path("meta/manifest.json")
JOURNAL = Path("meta/.dipa-journal.json")
LOCK = Path("meta/.dipa.lock")
CHECKED = Path("meta/.dipa-checked.json")
DATA_DIR = Path("data")
EPISODES_DIR = Path("meta/episodes")
ARTIFACTS_DIR = Path("dipa")
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_DIR = Path("videos")
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
TMP_MARK = ".tmp-"


def chunk_and_file(number: int) -> tuple[int, int]:
    """The (chunk_index, file_index) of the ``number``-th file, LeRobot's numbering."""
    return number // CHUNKS_SIZE, number % CHUNKS_SIZE


def file_number(chunk_index: int, file_index: int) -> int:
    return chunk_index * CHUNKS_SIZE + file_index


def data_path(number: int) -> Path:
    c, f = chunk_and_file(number)
    return Path(DATA_PATH.format(chunk_index=c, file_index=f))


def episodes_path(number: int) -> Path:
    c, f = chunk_and_file(number)
    return Path(EPISODES_PATH.format(chunk_index=c, file_index=f))


def video_path(key: str, number: int) -> Path:
    c, f = chunk_and_file(number)
    return Path(VIDEO_PATH.format(video_key=key, chunk_index=c, file_index=f))


def video_key(camera: str) -> str:
    return f"{IMAGES}{camera}"


CAMERA_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
"""A camera's name: it names a folder under ``videos/``."""


def camera_of(key: str) -> str | None:
    """The camera of feature key ``observation.images.<camera>``; None for any other key."""
    camera = key[len(IMAGES):] if key.startswith(IMAGES) else ""
    return camera if CAMERA_NAME.match(camera) else None


def video_numbers(root: Path, key: str) -> list[int]:
    """File numbers of the video files of feature ``key`` (links are not followed)."""
    found = []
    for path in (root / VIDEO_DIR / key).glob("chunk-*/file-*.mp4"):
        chunk, file = path.parent.name[6:], path.name[5:-4]
        if chunk.isdigit() and file.isdigit() and not path.parent.is_symlink():
            found.append(file_number(int(chunk), int(file)))
    return sorted(found)


def parquet_files(root: Path, folder: Path) -> list[Path]:
    """The parquet files LeRobot reads from ``folder``, in its order (sorted glob). Links are
    not followed (a dataset holding links is refused on open)."""
    return sorted(p for p in (root / folder).glob("*/*.parquet") if not p.parent.is_symlink())


def numbered_file(path: Path) -> int | None:
    """The file number of ``.../chunk-CCC/file-FFF.parquet``, or None for any other name."""
    chunk, file = path.parent.name, path.name
    if (chunk.startswith("chunk-") and chunk[6:].isdigit() and file.startswith("file-")
            and file.endswith(".parquet") and file[5:-8].isdigit()):
        return file_number(int(chunk[6:]), int(file[5:-8]))
    return None


def state_split(state_names: Sequence[str], environment_state_names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """The positions in the state vector of the robot's dimensions and of the environment's."""
    environment = set(environment_state_names)
    robot = np.array([i for i, n in enumerate(state_names) if n not in environment], np.int64)
    return robot, np.array([i for i, n in enumerate(state_names) if n in environment], np.int64)


def dipa_features(state_names: Sequence[str], action_names: Sequence[str],
                  environment_state_names: Sequence[str] = (), takeover: bool = False) -> dict[str, dict]:
    vec = lambda names: {"dtype": "float32", "shape": [len(names)], "names": list(names)}  # noqa: E731
    scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}  # noqa: E731
    robot, environment = state_split(state_names, environment_state_names)
    states = {STATE: vec([state_names[i] for i in robot])}
    if len(environment):
        states[ENVIRONMENT_STATE] = vec([state_names[i] for i in environment])
    features = {
        **states,
        ACTION: vec(action_names),
        DISTURBANCE: vec(action_names),
        MODE: scalar("int64"),
        ITERATION: scalar("int64"),
    }
    if takeover:
        features |= {INTERVENTION: scalar("bool"), OPERATOR_MODE: scalar("int64"),
                     OPERATOR_ACTION: vec(action_names)}
    return features | {
        "timestamp": scalar("float32"),
        "frame_index": scalar("int64"),
        "episode_index": scalar("int64"),
        "index": scalar("int64"),
        "task_index": scalar("int64"),
    }
