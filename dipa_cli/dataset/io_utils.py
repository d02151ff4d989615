"""Parquet files of a dataset: read one (checked to be a regular file of a size that fits in
memory), write a data file, an episodes file and ``meta/tasks.parquet`` as LeRobot writes them,
and turn columns into numpy arrays. What the values must be is ``rules``'."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dipa_cli import limits
from dipa_cli.dataset import paths
from dipa_cli.errors import DatasetError


def vector_column(values: np.ndarray, dtype) -> pa.Array:
    values = np.ascontiguousarray(values)
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), dtype), values.shape[1])


def column_to_numpy(column: pa.ChunkedArray | pa.Array, width: int | None) -> np.ndarray:
    """A parquet column as numpy: (T,) for scalars, (T, width) for list columns."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or pa.types.is_large_list(column.type):
        flat = column.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(column), width)
    return column.to_numpy(zero_copy_only=False)



def read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    """``pq.read_table`` with unreadable or incomplete files, and missing columns, reported as
    a ``DatasetError``."""
    try:
        with paths.open_regular(path) as f:  # opened once: what was checked is what is read
            metadata = pq.read_metadata(f)
            size = _decoded_bytes(metadata)
            if size > limits.MAX_DECODED_BYTES:
                raise DatasetError(f"{path} declares {metadata.num_rows} rows, {size} bytes once decoded (more "
                                   f"than the {limits.MAX_DECODED_BYTES} one file may take); it was not read")
            return pq.read_table(f, columns=columns)
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(f"{path} cannot be read: {str(err).splitlines()[0]}") from None


def _decoded_bytes(metadata: pq.FileMetaData) -> int:
    """Memory a parquet file takes once read, from its footer alone: rows × the schema's fixed
    widths, plus the encoded size of variable-width data."""
    def width(typ: pa.DataType) -> int:
        if pa.types.is_fixed_size_list(typ):
            return typ.list_size * width(typ.value_type)
        try:
            return max(1, typ.bit_width // 8)
        except ValueError:  # variable width: counted through the encoded size below
            return 8

    per_row = sum(width(field.type) for field in metadata.schema.to_arrow_schema())
    encoded = sum(metadata.row_group(i).total_byte_size for i in range(metadata.num_row_groups))
    return metadata.num_rows * per_row + encoded


# pandas' own metadata, so that ``pd.read_parquet`` (LeRobot's ``load_tasks``) restores the
# task string as the index without dipa importing pandas.
_TASKS_PANDAS_METADATA = json.dumps({
    "index_columns": ["task"],
    "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                        "metadata": {"encoding": "UTF-8"}}],
    "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                 "metadata": None},
                {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                 "metadata": None}],
    "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.3.3",
})


def write_tasks(path: Path, task: str) -> None:
    """``meta/tasks.parquet`` as LeRobot writes it: the task string is the pandas index."""
    table = pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array([task], pa.string())})
    pq.write_table(table.replace_schema_metadata({"pandas": _TASKS_PANDAS_METADATA}), path)


def write_data_file(table: pa.Table, path: Path) -> None:
    # column statistics only where LeRobot filters (episode_index): the others cost time
    pq.write_table(table, path, write_statistics=["episode_index", "index"], use_dictionary=False)


def write_episodes_file(table: pa.Table, path: Path) -> None:
    pq.write_table(table, path, write_statistics=False, use_dictionary=False)


def episodes_table(rows: list[dict]) -> pa.Table:
    """Rows of ``meta/episodes`` with LeRobot's column types (stats as lists of float64)."""
    names = list(rows[0])
    stat_names = [n for n in names if n.startswith("stats/")]
    lists = {}
    for leaf, counts in ((pa.float64(), False), (pa.int64(), True)):
        vectors = [n for n in stat_names if n.endswith("/count") == counts and np.ndim(rows[0][n]) == 1]
        lists |= _list_columns(rows, vectors, leaf)
    columns = {}
    for name in names:
        if name in lists:
            columns[name] = lists[name]
        elif name in stat_names:
            columns[name] = _nested_lists(np.stack([r[name] for r in rows]),
                                          pa.int64() if name.endswith("/count") else pa.float64())
        elif name == "tasks":
            columns[name] = pa.array([r[name] for r in rows], pa.list_(pa.string()))
        else:
            columns[name] = pa.array([r[name] for r in rows],
                                     pa.float64() if name.endswith("_timestamp") else pa.int64())
    return pa.table(columns)


def _list_columns(rows: list[dict], names: list[str], leaf: pa.DataType) -> dict[str, pa.Array]:
    """Columns ``names`` of one list per row (each row's value a vector), as slices of one list
    array: building a list array costs far more than its values, and a commit of one episode
    builds a hundred of them."""
    vectors = [np.asarray(r[name]) for name in names for r in rows]
    sizes = [len(v) for v in vectors]
    if not vectors or sum(sizes) > np.iinfo(np.int32).max:  # list offsets are int32
        return {name: _nested_lists(np.stack([r[name] for r in rows]), leaf) for name in names}
    offsets = np.zeros(len(sizes) + 1, np.int32)
    np.cumsum(sizes, out=offsets[1:])
    every = pa.ListArray.from_arrays(pa.array(offsets), pa.array(np.concatenate(vectors), leaf))
    return {name: every.slice(k * len(rows), len(rows)) for k, name in enumerate(names)}


def _nested_lists(stacked: np.ndarray, leaf: pa.DataType) -> pa.Array:
    """(R, d1, ..., dk) → R rows of k-deep nested lists (a vector's statistics are one list,
    an image's (C, 1, 1) three), built from the numbers without a Python list of each."""
    array = pa.array(stacked.reshape(-1), leaf)
    for width in reversed(stacked.shape[1:]):
        offsets = np.arange(0, len(array) + 1, width, dtype=np.int32)
        array = pa.ListArray.from_arrays(offsets, array)
    return array
