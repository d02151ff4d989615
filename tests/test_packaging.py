"""What a regular (non-editable) install holds: the schema travels in the sdist and the wheel."""

import os
import shutil
import subprocess
import sys
import tarfile
import zipfile
from importlib.resources import files
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOCUMENTED = sorted((REPO / "schema").glob("*.json"))
PACKAGED = [p.resolve().relative_to(REPO).as_posix() for p in DOCUMENTED]


def _build(kind: str, source: Path, out: Path) -> Path:
    code = f"import sys; from setuptools import build_meta; print(build_meta.build_{kind}(sys.argv[1]))"
    name = subprocess.run([sys.executable, "-c", code, str(out)], cwd=source, capture_output=True, text=True,
                          check=True).stdout.strip().splitlines()[-1]
    return out / name


def test_every_repository_schema_is_a_link_to_a_packaged_one():
    assert {p.name for p in DOCUMENTED} >= {"dipa-dataset.schema.json", "dipa-learned-system.schema.json",
                                            "dipa-checkpoint-set.schema.json"}
    for documented, packaged in zip(DOCUMENTED, PACKAGED):
        assert documented.is_symlink() and packaged.startswith("dipa_cli/")
        package = packaged.rsplit("/", 1)[0].replace("/", ".")
        assert documented.resolve() == Path(str(files(package) / documented.name)).resolve()


def test_wheel_built_from_the_sdist_loads_the_schema_outside_the_checkout(tmp_path):
    source = tmp_path / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source)
    shutil.copytree(REPO / "dipa_cli", source / "dipa_cli", ignore=shutil.ignore_patterns("__pycache__"))

    sdist = _build("sdist", source, tmp_path / "dist")
    with tarfile.open(sdist) as tar:
        top = tar.getnames()[0].split("/")[0]
        assert all(f"{top}/{p}" in tar.getnames() for p in PACKAGED)
        tar.extractall(tmp_path / "unpacked", filter="data")
    wheel = _build("wheel", tmp_path / "unpacked" / top, tmp_path / "dist")
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as whl:
        assert all(whl.read(p) == (REPO / p).read_bytes() for p in PACKAGED)
        whl.extractall(site)

    code = ("import sys, dipa_cli; from dipa_cli.dataset import sidecar; from dipa_cli.learning import system; "
            "sidecar._validator(); system._validator(system.SYSTEM_SCHEMA); print(dipa_cli.__file__)")
    env = {**os.environ, "PYTHONPATH": str(site)}
    loaded = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                            check=True).stdout.strip()
    assert Path(loaded).resolve().is_relative_to(site.resolve())
