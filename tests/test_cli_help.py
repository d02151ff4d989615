"""Every command and option explains itself: help text on each option, an example in each
command's help, and a first help line that ``dipa --help`` shows whole."""

import click
import pytest
from click.testing import CliRunner

from dipa_cli.cli import cli


def commands(group: click.Group, prefix: tuple[str, ...] = ()):
    for name, command in group.commands.items():
        yield prefix + (name,), command
        if isinstance(command, click.Group):
            yield from commands(command, prefix + (name,))


COMMANDS = dict(commands(cli))


def test_the_commands_are_all_found():
    assert {("collect",), ("run",), ("dataset", "info"), ("export-mcap",), ("tasks",)} <= set(COMMANDS)


@pytest.mark.parametrize("path", list(COMMANDS), ids=" ".join)
def test_every_option_has_help(path):
    options = [p for p in COMMANDS[path].params if isinstance(p, click.Option)]
    assert [o.name for o in options if not (o.help or "").strip()] == []


@pytest.mark.parametrize("path", list(COMMANDS), ids=" ".join)
def test_every_command_shows_an_example_of_itself(path):
    result = CliRunner().invoke(cli, [*path, "--help"])
    assert result.exit_code == 0
    example = result.output.split("Example", 1)
    assert len(example) == 2, result.output
    assert f"dipa {' '.join(path)}" in example[1]


@pytest.mark.parametrize("group", [(), ("dataset",)], ids=["dipa", "dipa dataset"])
def test_the_command_lists_show_each_first_line_whole(group):
    result = CliRunner().invoke(cli, [*group, "--help"], terminal_width=80)
    listed = result.output.split("Commands:", 1)[1].splitlines()[1:]
    entries = {line.split()[0]: line.split(None, 1)[1] for line in listed if line.strip()}
    target = COMMANDS[group] if group else cli
    assert set(entries) == set(target.commands)
    for name, shown in entries.items():
        first_line = target.commands[name].help.strip().splitlines()[0]
        assert shown == first_line, name


def flags(command) -> set[str]:
    return {flag for p in command.params if isinstance(p, click.Option) for flag in p.opts}


def test_one_vocabulary():
    """Retired names are gone everywhere, a dataset is always --dataset, and dipa run counts
    --iterations and --runs where the other commands name one --iter and training --seeds."""
    every = set().union(*(flags(c) for c in COMMANDS.values()))
    assert {"--iters", "--free-modes"}.isdisjoint(every)
    positional = {(path, p.name) for path, c in COMMANDS.items() for p in c.params if isinstance(p, click.Argument)}
    assert {name for _, name in positional} <= {"a", "b", "source", "recording"}, positional
    assert {"--iterations", "--runs", "--episodes", "--test-episodes", "--decoding"} <= flags(COMMANDS[("run",)])
    assert {"--seeds", "--iter"}.isdisjoint(flags(COMMANDS[("run",)]))
    assert {"--iter", "--seeds"} <= flags(COMMANDS[("train",)])
    assert {"--iter", "--test-episodes", "--decoding"} <= flags(COMMANDS[("evaluate",)])
    assert "--episodes" not in flags(COMMANDS[("evaluate",)])
    assert {"--dataset", "--episode-ids"} <= flags(COMMANDS[("export-mcap",)])


def test_a_task_declares_the_flags_that_set_its_options(monkeypatch):
    """The flags beside --option come from the tasks' declarations (``Task.flags``), not from the
    CLI: a task declaring one adds it, with its help, to the commands taking task options."""
    import dipa_cli.cli.options as options
    from dipa_cli.tasks.base import TaskFlag

    colour = TaskFlag("--colour", "colour", "Painting: the colour.", "Painting: the colours; repeat.",
                      choices=("red", "blue"), dataset_suffix="-{}")
    monkeypatch.setattr(options, "task_flags", lambda: [colour])
    got = {}

    @click.command(cls=options.TaskOptionsCommand)
    @options.task_options
    def paint(task_flags, extra_options):
        """Paint."""
        got.update(options.parse_task_options(task_flags, extra_options))

    result = CliRunner().invoke(paint, ["--colour", "red", "--option", "coats=2"])
    assert result.exit_code == 0, result.output
    assert got == {"colour": "red", "coats": 2}
    assert "Painting: the colour." in CliRunner().invoke(paint, ["--help"]).output
    assert CliRunner().invoke(paint, ["--colour", "green"]).exit_code == 2
    assert options.default_dataset("paint", "dipa", got).name == "paint-dipa-red"


def test_pick_and_place_declares_objects_and_threshold():
    from dipa_cli.cli.options import task_flags

    assert [(f.flag, f.option) for f in task_flags()][:2] == [("--objects", "n_objects"), ("--threshold", "threshold")]
