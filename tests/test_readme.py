"""Every command sequence the README and ``dipa --help`` show works as printed (with small
counts: fewer episodes, seeds, epochs and iterations)."""

import re
import shlex
from pathlib import Path

import pytest
from click.testing import CliRunner

from dipa_cli.cli import cli

README = Path(__file__).resolve().parents[1] / "README.md"
SMALL = {"--episodes": "1", "--seeds": "1", "--runs": "1", "--iterations": "2", "--test-episodes": "1"}


def shrink(args: list[str]) -> list[str]:
    out = []
    for i, a in enumerate(args):
        out.append(SMALL.get(args[i - 1], a) if i and args[i - 1] in SMALL else a)
    if out[0] in ("train", "run"):
        out += ["--epochs", "2"]
    if out[0] == "run":  # its datasets' names are read by no later command: one object is enough
        out = [("1" if out[i - 1] == "--objects" else a) for i, a in enumerate(out)] + ["--workers", "1"]
    return out


def readme_sequences() -> dict[str, list[list[str]]]:
    """The ``.venv/bin/dipa`` lines of each code block of the README's "Using it" section."""
    section = README.read_text().split("## Using it", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```\n(.*?)```", section, re.S)
    sequences = {}
    for n, block in enumerate(blocks):
        lines = block.replace("\\\n", " ").splitlines()
        commands = [shlex.split(line.split("#")[0])[1:] for line in lines if line.startswith(".venv/bin/dipa ")]
        if commands:
            sequences[f"readme-block-{n}"] = commands
    return sequences


def help_sequence() -> list[list[str]]:
    lines = cli.help.split("Typical loop", 1)[1].splitlines()[1:]
    return [shlex.split(line)[1:] for line in lines if line.strip().startswith("dipa ")]


SEQUENCES = {**readme_sequences(), "dipa --help": help_sequence()}


def test_the_readme_and_help_show_sequences():
    assert len(SEQUENCES) >= 3 and all(len(s) >= 2 for s in SEQUENCES.values())


@pytest.mark.parametrize("name", list(SEQUENCES))
def test_each_sequence_runs_as_printed(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for args in SEQUENCES[name]:
        result = CliRunner().invoke(cli, shrink(args))
        assert result.exit_code == 0, (args, result.stderr)
