"""The `tlocr` command line.

Conventions (DESIGN.md 5): exit 0 on success, 1 on a runtime failure, 2 on a usage error or
invalid input, 130 when interrupted; results go to stdout, logs and progress to stderr; a user
error is one line on stderr, never a traceback (``--debug`` shows it). Options come from the
command line, then ``TLOCR_<NAME>`` environment variables, then ``--config FILE``, then
defaults. Heavy libraries are imported inside the commands that use them, so that
``tlocr --help`` and ``tlocr case validate`` answer at once.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

from hifi_solver import SOLVER_VERSION, __version__
from pipelines.config import UsageError, load_config, resolve

__all__ = ["build_parser", "main"]

log = logging.getLogger("tlocr")

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line naming the command's help."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _handler(parser: argparse.ArgumentParser, run: Callable[[argparse.Namespace], int], **defaults: Any) -> None:
    """Attach a command's function and its resolvable options (name -> default) to its parser."""
    parser.set_defaults(run=run, resolvable=defaults)


# -- case --------------------------------------------------------------------------------------


def load_case(case_file: str | None, assignments: Sequence[str] = ()) -> Any:
    """The default case or a case file, with ``path=value`` assignments applied."""
    from hifi_solver.case import SimulationCase, default_case, parse_field_value

    try:
        case = SimulationCase.from_toml(case_file) if case_file else default_case()
        changes = {}
        for assignment in assignments:
            path, sep, text = assignment.partition("=")
            if not sep:
                raise UsageError(f"--set {assignment!r}: expected path=value, e.g. ring.land_width_upper=2e-4")
            changes[path.strip()] = parse_field_value(path.strip(), text.strip())
        return case.replace(**changes) if changes else case
    except ValueError as error:  # the case's own validation: the user's input, so a usage error
        raise UsageError(str(error)) from None


def _case_show(args: argparse.Namespace) -> int:
    case = load_case(args.options["case"], args.set)
    sys.stdout.write(case.to_toml())
    return EXIT_OK


def _case_validate(args: argparse.Namespace) -> int:
    load_case(args.file)
    print(f"{args.file}: valid case")
    return EXIT_OK


def _case_fields(args: argparse.Namespace) -> int:
    from hifi_solver.case import SimulationCase, default_case

    case = default_case()
    for path in SimulationCase.field_paths():
        meta = SimulationCase.field_info(path)
        value = case.get(path)
        shown = "(not set)" if value is None else repr(value)
        print(
            f"{path:34s} {shown:>22s} {meta['unit']:>6s}  {meta['allowed'].describe(meta['unit'])}  "
            f"[{meta['source']}] {meta['doc']}"
        )
    return EXIT_OK


def _add_case(commands: argparse._SubParsersAction) -> None:
    case = commands.add_parser("case", help="show, validate and list simulation cases")
    sub = case.add_subparsers(
        dest="case_command", required=True, metavar="{show,validate,fields}", parser_class=_Parser
    )
    show = sub.add_parser("show", help="print a case as TOML (the default case unless --case is given)")
    show.add_argument("--case", help="case TOML file (env TLOCR_CASE)")
    show.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="change one field by its dotted path, e.g. ring.land_width_upper=2e-4 (repeatable)",
    )
    _handler(show, _case_show, case=None)
    validate = sub.add_parser("validate", help="check a case file: exit 0 if valid, 2 naming the bad field if not")
    validate.add_argument("file", help="case TOML file")
    _handler(validate, _case_validate)
    fields = sub.add_parser("fields", help="list every case field with its default, unit, allowed range and source")
    _handler(fields, _case_fields)


# -- the parser and main -----------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="tlocr",
        description="Twin land oil control ring design: high-fidelity simulation, datasets, surrogate, optimisation.",
        epilog="Exit status: 0 ok, 1 runtime failure, 2 usage or invalid input, 130 interrupted.",
    )
    parser.add_argument("--version", action="version", version=f"tlocr {__version__} (solver {SOLVER_VERSION})")
    parser.add_argument("--config", metavar="FILE", help="TOML file of option defaults (env TLOCR_CONFIG)")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output on stderr")
    parser.add_argument("--debug", action="store_true", help="show the traceback of a failure")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)
    _add_case(commands)
    return parser


def _command_path(args: argparse.Namespace) -> tuple[str, ...]:
    path = [args.command]
    sub = getattr(args, f"{args.command}_command", None)
    if sub:
        path.append(sub)
    return tuple(path)


def main(argv: Sequence[str] | None = None) -> int:
    import os

    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose > 1 else logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        config = load_config(args.config or os.environ.get("TLOCR_CONFIG"))
        given = {name: getattr(args, name, None) for name in args.resolvable}
        resolved = resolve(_command_path(args), given, args.resolvable, config)
        args.options = resolved.values
        log.debug("options: %s", {k: (v, resolved.sources[k]) for k, v in resolved.values.items()})
        return args.run(args)
    except KeyboardInterrupt:
        print("tlocr: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except UsageError as error:
        if args.debug:
            raise
        print(f"tlocr: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:
        # The reader went away (e.g. `tlocr case show | head`): not a failure of ours.
        sys.stderr.close()
        return EXIT_OK
    except Exception as error:
        if args.debug:
            raise
        print(f"tlocr: failed: {type(error).__name__}: {error} (rerun with --debug for the traceback)", file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
