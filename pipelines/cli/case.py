"""`tlocr case`: show, validate and list simulation cases."""

from __future__ import annotations

import argparse
import sys

from pipelines.cli.common import EXIT_OK, Parser, add_case_options, handler, load_case


def _case_show(args: argparse.Namespace) -> int:
    case = load_case(args.options["case"], args.set, preset=args.preset)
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


def register(commands: argparse._SubParsersAction) -> None:
    """Add `tlocr case` to the command parsers."""
    case = commands.add_parser("case", help="show, validate and list simulation cases")
    sub = case.add_subparsers(dest="case_command", required=True, metavar="{show,validate,fields}", parser_class=Parser)
    show = sub.add_parser("show", help="print a case as TOML (the default case unless --case is given)")
    add_case_options(show)
    handler(show, _case_show, case=None)
    validate = sub.add_parser("validate", help="check a case file: exit 0 if valid, 2 naming the bad field if not")
    validate.add_argument("file", help="case TOML file")
    handler(validate, _case_validate)
    fields = sub.add_parser("fields", help="list every case field with its default, unit, allowed range and source")
    handler(fields, _case_fields)
