"""``meta/dipa.json``: load, build and check it against ``schema/dipa-dataset.schema.json``.

The schema ships inside this package (``dipa_cli/dataset/dipa-dataset.schema.json``); the
repository's ``schema/dipa-dataset.schema.json`` is a link to it.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from functools import lru_cache
from importlib.resources import files
from pathlib import Path

from dipa_cli import limits
from dipa_cli.dataset import layout, paths, rules
from dipa_cli.errors import DatasetError

SCHEMA_FILE = "dipa-dataset.schema.json"
FORMAT_VERSION = 2
"""2: the robot's state in ``observation.state``, the scene's in ``observation.environment_state``
(``environment_state_names``). 1: the whole state in ``observation.state``."""


@lru_cache(maxsize=1)
def _validator():
    import jsonschema

    schema = json.loads(files("dipa_cli.dataset").joinpath(SCHEMA_FILE).read_text(encoding="utf-8"))
    return jsonschema.Draft202012Validator(schema)


def schema_errors(meta) -> list[str]:
    """Every schema violation of ``meta``, each as ``path: message``, then (once it matches the
    schema) the task name and operators that ``rules.provenance_problems`` refuses."""
    errors = sorted(_validator().iter_errors(meta), key=lambda e: list(e.absolute_path))
    if errors:
        return [f"{'/'.join(map(str, e.absolute_path)) or '(top)'}: {e.message}" for e in errors]
    problems = [f"task: {p}" for p in rules.provenance_problems(task_name=meta["task"]["name"])]
    for i, entry in enumerate(meta["episodes"]):
        operator = entry["operator"]
        problems += [f"episodes/{i}: {p}" for p in rules.provenance_problems(operator_kind=operator["kind"],
                                                                             operator_id=operator["id"])]
    return problems


def validate_sidecar(meta) -> None:
    errors = schema_errors(meta)
    if errors:
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise DatasetError(f"meta/dipa.json does not match its schema: {errors[0]}{more}")


def check_format_version(root: Path, meta) -> None:
    """Refuse, in one line that says what to do, a sidecar of another format version."""
    version = meta.get("format_version") if isinstance(meta, dict) else None
    if version == FORMAT_VERSION or type(version) is not int:
        return  # a missing or odd version is the schema's to report
    if version < FORMAT_VERSION:
        raise DatasetError(f"{root} is a dipa format {version} dataset; this dipa reads format {FORMAT_VERSION} "
                           f"(robot and scene state apart, as LeRobot has them): run "
                           f"`dipa dataset upgrade --dataset {root}`")
    raise DatasetError(f"{root} is a dipa format {version} dataset, written by a newer dipa; this one reads "
                       f"format {FORMAT_VERSION}")


_VALIDATED: OrderedDict[bytes, None] = OrderedDict()
"""sha256 of the sidecar files this process has read and found valid, newest last: validating
one takes about 0.35 ms per episode entry, and a study's steps open an unchanged dataset again
and again (train, Σ, evaluate)."""
_VALIDATED_KEPT = 256


def load_sidecar(root: Path) -> dict:
    """``meta/dipa.json`` of the dataset at ``root``, checked against the schema (unless these
    very bytes were found valid before in this process)."""
    path = root / layout.SIDECAR
    data = paths.read_file(path, limits.MAX_METADATA_BYTES)
    meta = paths.loads_json(data, path)
    check_format_version(root, meta)
    digest = hashlib.sha256(data).digest()
    if digest in _VALIDATED:
        _VALIDATED.move_to_end(digest)
    else:
        validate_sidecar(meta)
        _VALIDATED[digest] = None
        if len(_VALIDATED) > _VALIDATED_KEPT:
            _VALIDATED.popitem(last=False)
    return meta


def new_sidecar(spec) -> dict:
    return {
        "format": "dipa",
        "format_version": FORMAT_VERSION,
        "task": {"name": spec.task_name, "config": spec.task_config},
        "method": spec.method,
        "modes": spec.modes,
        "cycle": spec.cycle,
        "state_names": spec.state_names,
        "environment_state_names": spec.environment_state_names,
        "action_names": spec.action_names,
        "sigma_history": [{
            "iteration": 1,
            "sigma": [0.0] * len(spec.action_names),
            "full_covariance": False,
            "provenance": {"source": "initial"},
        }],
        "episodes": [],
    }
