"""Options shared by several commands, and their conversion into library configs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import click

from dipa_cli import limits
from dipa_cli.methods import METHODS

DEFAULT_DATASETS = Path("datasets")

ITERATION = click.IntRange(1, limits.MAX_ITERATIONS)


class FiniteFloatRange(click.FloatRange):
    """A float range that also refuses nan (which compares false with every bound)."""

    def convert(self, value, param, ctx):
        value = super().convert(value, param, ctx)
        if not math.isfinite(value):
            self.fail(f"{value} is not a finite number", param, ctx)
        return value

METHOD_HELP = "Method: " + "; ".join(f"{m.name} = {m.summary}" for m in METHODS.values())


def method_option(**kw):
    return click.option("--method", type=click.Choice(list(METHODS)), default="dipa", show_default=True,
                        help=METHOD_HELP, **kw)


def task_flags() -> list:
    """The ``TaskFlag``s the installed tasks declare (``Task.flags``), each flag once, in the
    order of the tasks' names and their declarations. Read when a command that takes task
    options parses its arguments or prints its help, so that other commands load no task."""
    from dipa_cli.tasks.registry import available_tasks, task_class

    found: dict[str, object] = {}
    for name in available_tasks():
        try:
            flags = task_class(name).flags
        except Exception:  # noqa: BLE001 - a task that cannot load offers no flags; `--task` it to see why
            continue
        for flag in flags:
            found.setdefault(flag.flag, flag)
    return list(found.values())


def _click_option(flag, repeated: bool) -> click.Option:
    kind = click.Choice(list(flag.choices)) if flag.choices else click.IntRange(*flag.int_range)
    return click.Option([flag.flag, flag.option], type=kind, multiple=repeated,
                        help=flag.repeated_help if repeated else flag.help)


class TaskOptionsCommand(click.Command):
    """A command whose task flags (``task_flags``) stand before its ``--option``, found when it
    parses its arguments or prints its help; the callback gets them as ``task_flags``."""

    _flag_params: list | None = None

    def get_params(self, ctx):
        params = super().get_params(ctx)
        if self._flag_params is None:
            repeated = getattr(self.callback, "repeated_task_flags", False)
            self._flag_params = [_click_option(flag, repeated) for flag in task_flags()]
        at = next(i for i, p in enumerate(params) if p.name == "extra_options")
        return params[:at] + self._flag_params + params[at:]

    def invoke(self, ctx):
        flags = {param.name for param in self._flag_params or ()}
        ctx.params["task_flags"] = {key: ctx.params.pop(key) for key in list(ctx.params) if key in flags}
        return super().invoke(ctx)


def task_options(f):
    """The task flags (``--objects``, ``--threshold``: ``TaskOptionsCommand``) and --option
    KEY=VALUE; the command (``cls=TaskOptionsCommand``) gets ``task_flags`` and ``extra_options``."""
    return click.option("--option", "extra_options", multiple=True, metavar="KEY=VALUE",
                        help="Any other task option (repeatable); VALUE is parsed as JSON when it can be.")(f)


def task_grid_options(f):
    """The same task options for ``dipa run``, each repeatable: the runs cover every value given."""
    f.repeated_task_flags = True
    return click.option("--option", "extra_options", multiple=True, metavar="KEY=VALUE",
                        help="Any other task option (repeatable; repeat a KEY for several values); VALUE is parsed "
                             "as JSON when it can be.")(f)


def parse_task_grid(flags: dict[str, tuple], extra: tuple[str, ...]) -> dict:
    """Task option → the values given for it, in the order given, without repeats."""
    grid: dict[str, list] = {}
    pairs = [(key, value) for key, values in flags.items() for value in values]
    for item in extra:
        pairs += parse_key_values((item,), "--option").items()
    for key, value in pairs:
        values = grid.setdefault(key, [])
        if value not in values:
            values.append(value)
    return grid


def decoding_option(multiple: bool = False):
    """``--decoding constrained|free``; ``dipa run`` takes it repeated to evaluate with both."""
    return click.option("--decoding", type=click.Choice(["constrained", "free"]), multiple=multiple,
                        default=("constrained",) if multiple else "constrained", show_default=True,
                        help="Mode decoding: constrained = bound to the task's cycle (the paper's), free = arg-max "
                             "over all modes" + ("; repeat to evaluate with both." if multiple else "."))


def parse_task_options(flags: dict, extra: tuple[str, ...]) -> dict:
    """The task flags given and ``--option KEY=VALUE``s as task options."""
    return {key: value for key, value in flags.items() if value is not None} | parse_key_values(extra, "--option")


def parse_key_values(items: tuple[str, ...], param_hint: str) -> dict:
    """``KEY=VALUE`` items as a dict, each VALUE parsed as JSON when it can be."""
    options = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise click.BadParameter(f"{item!r} is not KEY=VALUE", param_hint=param_hint)
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options


def parse_device_options(args: list[str], devices: tuple[str, ...]) -> dict:
    """LeRobot's ``--DEVICE.KEY=VALUE`` arguments (``--teleop.type=so101_leader``) as
    ``{DEVICE: {KEY: VALUE}}``, a dotted KEY nesting (``--teleop.a.b=1``), each VALUE parsed as
    JSON when it can be; any other argument is refused."""
    found: dict = {}
    for arg in args:
        name, sep, value = arg.partition("=")
        device, _, key = name.removeprefix("--").partition(".")
        if not (name.startswith("--") and sep and device in devices and key and "" not in key.split(".")):
            raise click.UsageError(f"no such option or argument: {arg} (LeRobot devices take "
                                   f"{', '.join(f'--{d}.KEY=VALUE' for d in devices)})")
        table = found.setdefault(device, {})
        *path, last = key.split(".")
        for part in path:
            table = table.setdefault(part, {})
            if not isinstance(table, dict):
                raise click.UsageError(f"{arg}: --{device}.{part} is set already")
        table[last] = parse_key_values((f"v={value}",), arg)["v"]
    return found


def default_dataset(task: str, method: str, options: dict) -> Path:
    """``datasets/<task>-<method>`` and a part per task flag set (``TaskFlag.dataset_suffix``:
    ``-n<N>``, ``-<threshold>``) under the current folder."""
    name = f"{task}-{method}" + "".join(flag.dataset_suffix.format(options[flag.option])
                                        for flag in task_flags() if flag.option in options)
    return DEFAULT_DATASETS / name


class IndexList(click.ParamType):
    """Whole numbers and ranges, ``3,5-7`` → ``[3, 5, 6, 7]`` (sorted, without repeats)."""

    name = "IDS"

    def convert(self, value, param, ctx):
        if isinstance(value, list):
            return value
        ids: set[int] = set()
        for part in str(value).split(","):
            first, sep, last = part.strip().partition("-")
            if not first.isdigit() or (sep and not last.isdigit()):
                self.fail(f"{value!r} is not a list of numbers and ranges such as 3,5-7", param, ctx)
            lo, hi = int(first), int(last) if sep else int(first)
            if hi < lo:
                self.fail(f"{part.strip()!r} is not a range from a smaller to a larger number", param, ctx)
            if len(ids) + hi - lo >= limits.MAX_COUNT_OF_IDS:
                self.fail(f"{value!r} names more than {limits.MAX_COUNT_OF_IDS} ids", param, ctx)
            ids.update(range(lo, hi + 1))
        return sorted(ids)


class ModeLabelType(click.ParamType):
    """``VALUE=NAME:manual|auto`` → ``(VALUE, NAME, manual?)``: one row of an imported mode table."""

    name = "VALUE=NAME:manual|auto"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        number, sep, rest = str(value).partition("=")
        name, colon, kind = rest.rpartition(":")
        try:
            number = int(number)
        except ValueError:
            number = None
        if number is None or not sep or not colon or not name or kind not in ("manual", "auto"):
            self.fail(f"{value!r} is not VALUE=NAME:manual or VALUE=NAME:auto, e.g. 0=reach:manual", param, ctx)
        return number, name, kind == "manual"


def choose_offscreen_gl() -> None:
    """Before MuJoCo is imported: without a display and without MUJOCO_GL, render offscreen with
    EGL (MuJoCo would otherwise fail to find an OpenGL platform); PYOPENGL_PLATFORM follows."""
    import os

    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def parse_size(text: str, option: str) -> tuple[int, int]:
    """``WxH`` as (width, height)."""
    from dipa_cli.errors import DipaError

    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.isdigit() and len(p) <= 5 for p in parts):
        raise DipaError(f"{option} must be WIDTHxHEIGHT, e.g. 128x128; got {text!r}")
    return int(parts[0]), int(parts[1])
