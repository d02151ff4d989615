"""dipa's LeRobot plugins are distributions LeRobot finds: named ``lerobot_env_*``,
``lerobot_policy_*``, ``lerobot_robot_*``, each importable by that name (LeRobot imports a
plugin by its distribution name), and installed by the environment's set-up."""

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PLUGINS = sorted((REPO / "plugins").iterdir())


def test_there_is_a_plugin_for_envs_policies_and_robots():
    assert [p.name for p in PLUGINS] == ["lerobot_env_dipa", "lerobot_policy_dipa", "lerobot_robot_dipa_sim"]


@pytest.mark.parametrize("plugin", PLUGINS, ids=[p.name for p in PLUGINS])
def test_the_wheel_is_named_and_holds_the_module_lerobot_imports(plugin, tmp_path):
    source = tmp_path / plugin.name  # a copy: building writes beside the sources
    shutil.copytree(plugin, source, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info", "build"))
    code = "import sys; from setuptools import build_meta; print(build_meta.build_wheel(sys.argv[1]))"
    name = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=source, capture_output=True, text=True,
                          check=True).stdout.strip().splitlines()[-1]
    with zipfile.ZipFile(tmp_path / name) as wheel:
        metadata = next(n for n in wheel.namelist() if n.endswith(".dist-info/METADATA"))
        assert f"Name: {plugin.name}\n" in wheel.read(metadata).decode()
        assert f"{plugin.name}/__init__.py" in wheel.namelist()


def test_the_environment_set_up_installs_every_plugin():
    makefile = (REPO / "Makefile").read_text()
    assert "$(addprefix -e ,$(wildcard plugins/*))" in makefile and "$(wildcard plugins/*/pyproject.toml)" in makefile


@pytest.mark.parametrize("plugin", PLUGINS, ids=[p.name for p in PLUGINS])
def test_importing_a_plugin_registers_it_with_lerobot(plugin):
    code = (f"import sys; sys.path.insert(0, {str(plugin)!r}); import {plugin.name}; "
            "from lerobot.envs.configs import EnvConfig; from lerobot.configs.policies import PreTrainedConfig; "
            "from lerobot.robots import RobotConfig; "
            "print(sorted({'dipa', 'dipa_sim_arm'} & {*EnvConfig.get_known_choices(), "
            "*PreTrainedConfig.get_known_choices(), *RobotConfig.get_known_choices()}))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    expected = {"lerobot_env_dipa": "['dipa']", "lerobot_policy_dipa": "['dipa']",
                "lerobot_robot_dipa_sim": "['dipa_sim_arm']"}[plugin.name]
    assert out.stdout.strip().splitlines()[-1] == expected
