"""Bounds on every size, count and rate that comes from an option or a file.

Datasets, recordings and options come from other machines; each of these numbers is checked
before anything is allocated or written, so a hostile value (an fps of 1e7 in a 30 KB file)
is refused instead of turning into millions of frames.
"""

from __future__ import annotations

from dipa_cli.errors import DipaError

MAX_FPS = 1000
"""Frames per second of a dataset or a task."""
MAX_EPISODE_FRAMES = 1_000_000
"""Frames of one episode (a task's step limit, one resampled recording episode)."""
MAX_IMPORT_FRAMES = 10 * MAX_EPISODE_FRAMES
"""Frames one import appends."""
MAX_EPISODES = 100_000
"""Episodes one command collects, evaluates, imports or exports."""
MAX_COUNT_OF_IDS = 10 * MAX_EPISODES
"""Ids one option names (``--episode-ids 0-999``)."""
MAX_ITERATIONS = 1000
"""DIPA iterations of one run or one dataset."""
MAX_SEEDS = 1000
"""Training seeds of one call, runs per method and variant of one experiment."""
MAX_SEED = 2**63 - 1
"""Root seeds are stored as int64."""
MAX_EPOCHS = 1_000_000
MAX_WORKERS = 256
MAX_LAYER_WIDTH = 65_536
MAX_LAYERS = 16
"""Hidden layers of one network: what a checkpoint may declare (``dipa-learned-system.schema.json``)."""
MAX_NETWORK_BYTES = 1 << 30
"""Float32 weights of one network: a checkpoint declaring more is refused unread, a training that
would make more is refused before it starts."""
MAX_BATCH_SIZE = 1 << 24
MAX_VECTOR_WIDTH = 4096
"""Dimensions of a state or an action vector."""
MAX_MODES = 256
MAX_RECORDING_BYTES = 8 << 30
"""Decompressed size of the chunks of one MCAP recording."""
MAX_MAPPING_BYTES = 1 << 20
"""An MCAP mapping file names a few topics and fields."""
MAX_KEY_MAP_BYTES = 64 << 10
"""A human operator's key map names a few dozen keys."""
MAX_EVENTS_BYTES = 16 << 20
"""A file of scripted key presses."""
MAX_SCRIPTED_PRESSES = 1_000_000
"""Key presses one file of scripted presses may give, ``repeat`` counted."""

MAX_STEP_BYTES = 4 << 30
"""Bytes of the files one step on a cluster node is sent or sends back (``loop.cluster``)."""
MAX_STEP_FILES = 100_000
"""Files one step on a cluster node sends back."""

MAX_TASK_FILE_BYTES = 1 << 20
"""A task file or a mode-labelling rules file declares a few modes, names and limits."""

MAX_JOURNAL_BYTES = 16 << 20
"""A commit journal names a few files per commit; anything larger is not one."""
MAX_COUNT = 10**9
"""Episodes or frames a dataset may count."""
MAX_LOOSE_FILES = 16
"""Data files a collection leaves before its end merges them all (see ``DipaDataset.compact``)."""
MAX_DECODED_BYTES = 4 << 30
"""Memory one parquet file may take once read, judged from its footer before reading it (a few
kilobytes of run-length-encoded zeros can declare billions of rows)."""
MAX_METADATA_BYTES = 256 << 20
"""``info.json``, ``stats.json``, ``dipa.json`` and the manifest are read whole: larger ones are refused."""

MIN_CAMERA_SIDE = 32
MAX_CAMERA_WIDTH, MAX_CAMERA_HEIGHT = 640, 480
"""Camera frames (``--camera-size``): the offscreen buffer the scenes declare bounds them; the AV1
encoder fails on sides below 32."""
MAX_VIDEO_BYTES = 4 << 30
"""One video file of a camera stream."""
MAX_FILE_BYTES = 1 << 40
"""Any one file of a dataset as its manifest lists it (checkpoints included): a size beyond is not one."""


def check_range(what: str, value, low, high) -> None:
    """Refuse ``value`` unless it is an integer with ``low <= value <= high``."""
    if type(value) is not int or not low <= value <= high:
        raise DipaError(f"{what} must be an integer from {low} to {high}, got {value!r}")
