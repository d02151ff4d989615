"""``meta/dipa.json``: load, build and check it against ``schema/dipa-dataset.schema.json``.

The schema ships inside this package (``dipa_cli/dataset/dipa-dataset.schema.json``); the
repository's ``schema/dipa-dataset.schema.json`` is a link to it.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib.resources import files
from pathlib import Path

from dipa_cli.dataset import layout, paths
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
    """Every schema violation of ``meta``, each as ``path: message``."""
    errors = sorted(_validator().iter_errors(meta), key=lambda e: list(e.absolute_path))
    return [f"{'/'.join(map(str, e.absolute_path)) or '(top)'}: {e.message}" for e in errors]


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


def load_sidecar(root: Path) -> dict:
    meta = paths.read_json(root / layout.SIDECAR)
    check_format_version(root, meta)
    validate_sidecar(meta)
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
