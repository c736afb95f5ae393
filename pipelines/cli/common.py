"""What every `tlocr` command shares: the parser class, exit codes, option registration, cases."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

from pipelines.cli.config import UsageError

__all__ = [
    "EXIT_FAILURE",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_USAGE",
    "Parser",
    "UsageError",
    "add_allow_large",
    "add_case_options",
    "dataset_dir",
    "handler",
    "load_case",
    "output_dir",
    "refuse_large",
    "shown_scalars",
]

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


def shown_scalars() -> tuple[tuple[str, str, float, str], ...]:
    """The scalars the commands show for a design (hifi_solver.outputs): (summary key,
    label, display scale, display unit) each."""
    from hifi_solver import outputs

    return tuple((s.name, s.label, s.display_scale, s.display_unit) for s in outputs.scalars(shown=True))


class Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line naming the command's help."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def dataset_dir(value: str, *, may_begin: bool = False) -> Any:
    """The --data option as a Path to an existing dataset store, or a UsageError saying what is wrong.
    With ``may_begin``, a folder that does not exist yet or is empty is one too: the command begins
    a store there (checked writable, nothing created)."""
    from pathlib import Path

    if not value:
        raise UsageError("--data DIR is required: a dataset directory made by tlocr generate")
    path = Path(value)
    if (path / "metadata.json").is_file():
        return path
    if may_begin and not (path.is_dir() and any(path.iterdir())):
        return output_dir(value, "--data")
    begin = " or a new or empty folder to begin one" if may_begin else ""
    raise UsageError(f"--data {path}: not a dataset directory (no metadata.json); make one with tlocr generate{begin}")


def output_dir(value: Any, option: str = "--out") -> Any:
    """An output folder option as a Path once it is known that the folder can be made and written
    (nothing is created), or a UsageError saying why not."""
    from pathlib import Path

    from hifi_solver.files import unwritable_reason

    if not isinstance(value, str) or not value:
        raise UsageError(f"{option} DIR is required: a folder for the results")
    if reason := unwritable_reason(value):
        raise UsageError(f"{option} {value}: {reason}")
    return Path(value)


def add_allow_large(parser: argparse.ArgumentParser, what: str) -> None:
    """The --allow-large flag: go ahead with ``what`` though its estimate is over the limits."""
    parser.add_argument("--allow-large", dest="allow_large", action="store_true",
                        help=f"{what} even when estimated at over an hour or half this machine's memory")  # fmt: skip


def refuse_large(cost: Any, allow_large: bool, advice: str) -> None:
    """UsageError with the estimate when ``cost`` (hifi_solver.cost.Cost) is too large and not allowed."""
    if cost.too_large() and not allow_large:
        raise UsageError(f"{cost.describe()}: over the limit; {advice}, or give --allow-large to go ahead")


def handler(parser: argparse.ArgumentParser, run: Callable[[argparse.Namespace], int], **defaults: Any) -> None:
    """Attach a command's function and its resolvable options (name -> default) to its parser."""
    parser.set_defaults(run=run, resolvable=defaults)


def add_case_options(parser: argparse.ArgumentParser, *, what: str = "the case") -> None:
    """The --case FILE and repeatable --set PATH=VALUE options that every case-taking command has."""
    parser.add_argument(
        "--case", help=f"case TOML file for {what} (env TLOCR_CASE; default: the embedded default case)"
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="change one case field by its dotted path, e.g. ring.land_width_upper=2e-4 (repeatable)",
    )
    from hifi_solver.presets import PRESETS

    parser.add_argument(
        "--preset",
        choices=tuple(PRESETS),
        help="a named study's changes to the case, before the --set ones (hifi_solver.presets)",
    )


def load_case(case_file: str | None, assignments: Sequence[str] = (), *, preset: str | None = None) -> Any:
    """The default case or a case file, with a preset's changes and then ``path=value`` assignments applied."""
    from hifi_solver.case import SimulationCase, default_case, parse_field_value
    from hifi_solver.presets import preset_case

    try:
        case = SimulationCase.from_toml(case_file) if case_file else default_case()
        if preset is not None:
            case = preset_case(preset, case)
        changes = {}
        for assignment in assignments:
            path, sep, text = assignment.partition("=")
            if not sep:
                raise UsageError(f"--set {assignment!r}: expected path=value, e.g. ring.land_width_upper=2e-4")
            changes[path.strip()] = parse_field_value(path.strip(), text.strip())
        return case.replace(**changes) if changes else case
    except ValueError as error:  # the case's own validation: the user's input, so a usage error
        raise UsageError(str(error)) from None
