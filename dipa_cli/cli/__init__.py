"""The ``dipa`` command line. Each command turns its options into a config and calls one
library function; errors become one line on stderr and exit status 2, here and only here."""

from __future__ import annotations

import os
import sys

import click

from dipa_cli.errors import DipaError


class DipaGroup(click.Group):
    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except DipaError as err:
            click.echo(f"error: {err}", err=True)
            sys.exit(2)
        except click.exceptions.NoArgsIsHelpError:
            raise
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
            click.echo(f"error: {err.strerror or err}{f': {err.filename}' if err.filename else ''}", err=True)
            sys.exit(2)
        except KeyboardInterrupt:
            click.echo("interrupted; every completed episode is kept", err=True)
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
