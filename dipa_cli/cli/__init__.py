"""The ``dipa`` command line. Each command turns its options into a config and calls one
library function; errors become one line on stderr and exit status 2, here and only here."""

from __future__ import annotations

import difflib
import errno
import os
import signal
import sys

import click

from dipa_cli.errors import DipaError

VOCABULARY = {
    "--iter": "one DIPA iteration k",
    "--iterations": "how many iterations",
    "--episodes": "how many episodes",
    "--episode-ids": "a list of episode indices",
    "--test-episodes": "evaluation episodes per seed",
    "--seeds": "how many training seeds",
    "--seed": "a root seed",
    "--runs": "runs per method and variant",
    "--dataset": "a dataset folder",
    "--experiment": "a dipa run folder",
}
"""The options whose names people mix up (``--iters``, ``--episode``), with what each means."""


_KEPT = "; what was committed before is kept"
_NO_ROOM = {errno.ENOSPC: f" — the disk is full: free some space and run the command again{_KEPT}",
            errno.EDQUOT: f" — over the disk quota: free some space and run the command again{_KEPT}",
            errno.EFBIG: f" — a file would pass the size this process or file system allows{_KEPT}"}
"""Advice after a write that found no room; every write of a dataset is a commit that lands whole or not at all."""


class DipaGroup(click.Group):
    def resolve_command(self, ctx, args):
        name, command, args = super().resolve_command(ctx, args)
        if command is not None and command.context_settings.get("ignore_unknown_options"):
            # such a command (collect) passes LeRobot's --DEVICE.KEY=VALUE on; any other unknown
            # option would otherwise surface later as a missing required one
            known = {opt for param in command.get_params(ctx) for opt in param.opts}
            for arg in args:
                if arg == "--":
                    break
                option = arg.partition("=")[0]
                if option.startswith("--") and "." not in option and option not in known:
                    err = click.NoSuchOption(option)
                    err.command = command
                    raise err
        return name, command, args

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except DipaError as err:
            click.echo(f"error: {err}", err=True)
            sys.exit(2)
        except click.exceptions.NoArgsIsHelpError:
            raise
        except click.NoSuchOption as err:
            command = err.ctx.command if err.ctx is not None else err.command
            path = err.ctx.command_path if err.ctx is not None else f"{ctx.command_path} {command.name}"
            click.echo(f"error: {no_such_option(err.option_name, command)} (see `{path} --help`)", err=True)
            sys.exit(2)
        except click.ClickException as err:
            # an option of the wrong type or out of range: one line like every other refusal
            hint = f" (see `{err.ctx.command_path} --help`)" if getattr(err, "ctx", None) else ""
            click.echo(f"error: {err.format_message()}{hint}", err=True)
            sys.exit(2)
        except BrokenPipeError:
            # the reader (e.g. `| head`) closed stdout; the work is done, say nothing more
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            sys.exit(141)
        except OSError as err:
            advice = _NO_ROOM.get(err.errno, "")
            click.echo(f"error: {err.strerror or err}{f': {err.filename}' if err.filename else ''}{advice}", err=True)
            sys.exit(2)
        except Exception as err:
            if type(err).__module__ == "mujoco" and "OpenGL" in str(err):
                gl = os.environ.get("MUJOCO_GL")
                click.echo(f"error: MuJoCo could not render offscreen{f' with MUJOCO_GL={gl}' if gl else ''}: "
                           f"set MUJOCO_GL=egl (a GPU's or Mesa's EGL) or MUJOCO_GL=osmesa, or run under a "
                           f"display", err=True)
                sys.exit(2)
            raise
        except KeyboardInterrupt as err:
            # the command is ending: a second Ctrl-C while it says so must not cut the line or
            # end the process by the signal instead of the exit status
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            click.echo(str(err) or "interrupted; every completed episode is kept", err=True)
            sys.exit(130)


@click.group(cls=DipaGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="dipa")
def cli():
    """dipa — robust imitation learning under partial automation (DIPA).

    Learns an operator's manual actions and mode switching from demonstrations recorded
    in LeRobot v3.0 datasets, with disturbance injected into the manual actions.

    \b
    Typical loop:
      dipa collect --task pick_place --iter 1 --dataset datasets/pp
      dipa train --dataset datasets/pp --iter 1
      dipa update-disturbance --dataset datasets/pp --iter 1
      dipa collect --task pick_place --iter 2 --dataset datasets/pp
      dipa train --dataset datasets/pp --iter 2
      dipa evaluate --dataset datasets/pp --iter 2 --test-episodes 10
      dipa report --dataset datasets/pp

    \b
    Vocabulary (every command):
      --iter K          one DIPA iteration;  --iterations K  how many (dipa run)
      --episodes N      episodes collected;  --test-episodes N  evaluation episodes per seed
      --seeds N         training seeds;      --runs N  runs per method and variant (dipa run)
      --dataset DIR     the dataset a command reads or writes; --out  what it writes anew
      --decoding constrained|free   how the mode policy picks modes
    """


def no_such_option(option: str, command: click.Command) -> str:
    """No such option, and the options of this command or of the vocabulary it may have meant."""
    own = _long_options(command)
    elsewhere: dict[str, str] = {}
    for name, other in cli.commands.items():
        for opt in _long_options(other):
            elsewhere.setdefault(opt, name)
    vocabulary = [opt for opt in VOCABULARY if opt in elsewhere]
    close = difflib.get_close_matches(option, [*own, *(o for o in vocabulary if o not in own)], n=4, cutoff=0.7)
    close += [o for o in vocabulary if o.startswith(option) and o != option and o not in close]
    named = []
    for match in close:
        meaning = VOCABULARY.get(match)
        where = "" if match in own else f", an option of `dipa {elsewhere[match]}`"
        named.append(match + (f" ({meaning}{where})" if meaning else ""))
    return f"no such option {option}" + (f"; did you mean {' or '.join(named)}?" if named else "")


def _long_options(command) -> list[str]:
    """Its long options, the task flags a ``TaskOptionsCommand`` adds among them."""
    params = command.get_params(click.Context(command))
    return [opt for param in params for opt in param.opts if opt.startswith("--")]


def main() -> None:
    cli(prog_name="dipa")


def _add_commands() -> None:
    from dipa_cli.cli.collect_cmd import collect
    from dipa_cli.cli.dataset_cmds import dataset
    from dipa_cli.cli.export_policy_cmd import export_policy
    from dipa_cli.cli.learn_cmds import evaluate, train, update_disturbance
    from dipa_cli.cli.list_cmds import methods, operators, tasks
    from dipa_cli.cli.mcap_cmds import export_mcap_cmd, import_mcap_cmd
    from dipa_cli.cli.report_cmd import report
    from dipa_cli.cli.run_cmd import demo, run
    from dipa_cli.cli.view_cmd import view

    for command in (collect, train, update_disturbance, evaluate, run, report, demo, dataset, export_mcap_cmd,
                    import_mcap_cmd, export_policy, view, methods, tasks, operators):
        cli.add_command(command)


_add_commands()
