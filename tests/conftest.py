import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import contextlib
import hashlib
import random
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from dipa_cli.dataset import DatasetSpec, Episode

MODES = [{"id": 0, "name": "approach", "manual": False}, {"id": 1, "name": "reach", "manual": True},
         {"id": 2, "name": "lift", "manual": False}, {"id": 3, "name": "place", "manual": True}]


@pytest.fixture
def spec() -> DatasetSpec:
    return DatasetSpec(task_name="toy", task_config={"n_objects": 1}, modes=MODES, cycle=[0, 1, 2, 3],
                       state_names=[f"s{i}" for i in range(7)], action_names=["dx", "dy", "dz", "dtheta"],
                       fps=10, method="dipa")


def make_episode(rng: np.random.Generator, length: int = 40, iteration: int = 1, seed: int = 0) -> Episode:
    mode = (np.arange(length) * 4 // length).astype(np.int64)
    manual = np.isin(mode, [1, 3])[:, None]
    return Episode(state=rng.normal(size=(length, 7)), action=rng.normal(size=(length, 4)),
                   disturbance=rng.normal(scale=0.01, size=(length, 4)) * manual, mode=mode,
                   iteration=iteration, seed=seed, success=bool(seed % 2), operator_id="test-op")


@pytest.fixture
def episodes() -> list[Episode]:
    rng = np.random.default_rng(7)
    return [make_episode(rng, length=30 + 5 * i, seed=i) for i in range(4)]


def kill_at_replace(n: int) -> None:
    """Make this process kill itself with SIGKILL at its n-th ``os.replace`` (0: never), as a
    power cut at that point of a commit would stop it: for the children of the crash tests."""
    kill_at_file_change(n, ("replace",))


def kill_at_file_change(n: int, calls=("replace", "rename", "unlink", "rmdir"), count_file: str | None = None) -> None:
    """Make this process kill itself with SIGKILL at its n-th call of any of ``os``'s ``calls``
    (0: never); with ``count_file``, write there how many it made when it exits."""
    import atexit
    import signal

    made = [0]

    def counted(call):
        def change(*args, **kwargs):
            made[0] += 1
            if made[0] == n:
                os.kill(os.getpid(), signal.SIGKILL)
            return call(*args, **kwargs)
        return change

    for name in calls:
        setattr(os, name, counted(getattr(os, name)))
    if count_file:
        atexit.register(lambda: Path(count_file).write_text(str(made[0])))


def tree_digest(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root`` (the lock file aside), to prove nothing changed."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".dipa.lock"}


DOUBLES = Path(__file__).parent / "doubles"


@pytest.fixture
def install_plugin(tmp_path, monkeypatch):
    """``install_plugin(distribution, {group: {name: "module:attr"}})`` makes a package of
    ``tests/doubles`` an installed distribution with those entry points, as ``pip install``
    would: a dist-info in a folder on ``sys.path``. Undone after the test."""
    import importlib

    from dipa_cli.operators import registry as operators
    from dipa_cli.tasks import registry

    site = tmp_path / "site-packages"
    site.mkdir()
    monkeypatch.syspath_prepend(str(DOUBLES))
    monkeypatch.syspath_prepend(str(site))

    def install(distribution: str, entry_points: dict[str, dict[str, str]] | None = None) -> None:
        info = site / f"{distribution}-0.1.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {distribution}\nVersion: 0.1\n")
        (info / "entry_points.txt").write_text("".join(
            f"[{group}]\n" + "".join(f"{name} = {target}\n" for name, target in names.items())
            for group, names in (entry_points or {}).items()))
        importlib.invalidate_caches()
        registry._entry_points.cache_clear()
        operators._group.cache_clear()

    yield install
    registry._entry_points.cache_clear()
    operators._group.cache_clear()


PLUGINS = Path(__file__).resolve().parents[1] / "plugins"


@pytest.fixture
def lerobot_plugins(tmp_path) -> dict[str, str]:
    """The environment of a subprocess that sees dipa's LeRobot plugin distributions (``plugins/``)
    as ``pip install -e plugins/<name>`` would make them seen: a dist-info of each in a folder on
    its path, the plugin's folder and this checkout on ``PYTHONPATH``."""
    site = tmp_path / "plugin-site"
    for folder in sorted(PLUGINS.iterdir()):
        info = site / f"{folder.name}-0.1.0.dist-info"
        info.mkdir(parents=True)
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {folder.name}\nVersion: 0.1.0\n")
    path = [str(site), *(str(p) for p in sorted(PLUGINS.iterdir())), str(PLUGINS.parent)]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(path + [os.environ.get("PYTHONPATH", "")]),
            "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


@contextlib.contextmanager
def virtual_display(screen: str = "1280x900x24"):
    """A virtual X server (Xvfb) of its own; yields its name, e.g. ":4711", once xdotool
    connects to it. The number is random: sessions sharing a machine share X's abstract socket
    names, so a number that looks free (or one ``-displayfd`` picks) may be another's."""
    for number in random.Random().sample(range(100, 30000), 5):
        server = subprocess.Popen(["Xvfb", f":{number}", "-screen", "0", screen, "-nolisten", "tcp", "-noreset"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 20
            while server.poll() is None and time.monotonic() < deadline:
                if subprocess.run(["xdotool", "getmouselocation"], env={**os.environ, "DISPLAY": f":{number}"},
                                  capture_output=True).returncode == 0:
                    yield f":{number}"
                    return
                time.sleep(0.2)
        finally:
            server.terminate()
            try:
                server.wait(timeout=10)
            except subprocess.TimeoutExpired:
                server.kill()
                server.wait()
    pytest.fail("Xvfb did not start")
