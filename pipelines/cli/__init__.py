"""The `tlocr` command line.

Conventions (docs/model.md 5): exit 0 on success, 1 on a runtime failure, 2 on a usage error or
invalid input, 130 when interrupted; results go to stdout, logs and progress to stderr; a user
error is one line on stderr, never a traceback (``--debug`` shows it). Options come from the
command line, then ``TLOCR_<NAME>`` environment variables, then ``--config FILE``, then
defaults. Heavy libraries are imported inside the commands that use them, so that
``tlocr --help`` and ``tlocr case validate`` answer at once.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from hifi_solver import SOLVER_VERSION, __version__
from pipelines.cli.common import EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, Parser, UsageError
from pipelines.cli.config import check_sections, load_config, resolve
from pipelines.tracking import mlflow_defaults

__all__ = ["build_parser", "main"]

log = logging.getLogger("tlocr")

# Each module adds its commands with `register(commands)`; they import heavy libraries only
# inside the command functions.
COMMAND_MODULES = (
    "pipelines.cli.case",
    "pipelines.cli.simulate",
    "pipelines.cli.surface",
    "pipelines.cli.section",
    "pipelines.cli.figures",
    "pipelines.cli.dataset",
    "pipelines.cli.surrogate",
    "pipelines.cli.optimize",
    "pipelines.cli.explore",
)


# -- the parser and main -----------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="tlocr",
        description="Twin land oil control ring design: high-fidelity simulation, datasets, surrogate, optimisation.",
        epilog="Exit status: 0 ok, 1 runtime failure, 2 usage or invalid input, 130 interrupted.",
    )
    parser.add_argument("--version", action="version", version=f"tlocr {__version__} (solver {SOLVER_VERSION})")
    parser.add_argument("--config", metavar="FILE", help="TOML file of option defaults (env TLOCR_CONFIG)")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output on stderr")
    parser.add_argument("--debug", action="store_true", help="show the traceback of a failure")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(commands)
    return parser


def _command_path(args: argparse.Namespace) -> tuple[str, ...]:
    path = [args.command]
    sub = getattr(args, f"{args.command}_command", None)
    if sub:
        path.append(sub)
    return tuple(path)


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The parsers of a parser's commands, by name."""
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices


def _option_types(parser: argparse.ArgumentParser, args: argparse.Namespace) -> dict[str, type]:
    """The command-line type of each resolvable option of the command ``args`` ran (str if untyped)."""
    for name in _command_path(args):
        parser = _subcommands(parser)[name]
    return {a.dest: a.type if callable(a.type) else str for a in parser._actions if a.dest in args.resolvable}


def _interrupted(error: BaseException | None) -> bool:
    """Whether ``error`` is a Ctrl-C or was raised while handling one (SQLAlchemy's error for the
    transaction a Ctrl-C cut short, say)."""
    seen = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, KeyboardInterrupt):
            return True
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return False


class _NoInterruptTracebacks(logging.Filter):
    """Drops a library's log record of an error a Ctrl-C caused (SQLAlchemy logs the query it
    stopped with a traceback): the interrupt is said once, in one line, by :func:`main`."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (record.exc_info and _interrupted(record.exc_info[1]))


def main(argv: Sequence[str] | None = None) -> int:
    import os

    mlflow_defaults()  # before any command imports mlflow: no telemetry, bounded retries (pipelines.tracking)
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose > 1 else logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    for log_handler in logging.getLogger().handlers:
        if not any(isinstance(f, _NoInterruptTracebacks) for f in log_handler.filters):
            log_handler.addFilter(_NoInterruptTracebacks())
    try:
        config = load_config(args.config or os.environ.get("TLOCR_CONFIG"))
        check_sections(config, list(_subcommands(parser)))
        given = {name: getattr(args, name, None) for name in args.resolvable}
        resolved = resolve(_command_path(args), given, args.resolvable, config, types=_option_types(parser, args))
        args.options = resolved.values
        args.sources = resolved.sources  # where each option came from ("default": not given)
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
        if _interrupted(error):  # a library's cleanup failing after the Ctrl-C: still the interrupt
            print("tlocr: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        print(f"tlocr: failed: {type(error).__name__}: {error} (rerun with --debug for the traceback)", file=sys.stderr)
        return EXIT_FAILURE
