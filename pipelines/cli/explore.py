"""`tlocr explore`: the design explorer page, served on 127.0.0.1 (pipelines.explorer)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from pipelines.cli.common import EXIT_INTERRUPTED, EXIT_OK, UsageError, add_case_options, handler, load_case

DEFAULT_PORT = 8765


def _record(folder: Path) -> dict:
    """The loop record of a `tlocr optimize` folder, or a UsageError saying why there is none or
    why the Pareto chart cannot draw it (pipelines.explorer.check_record)."""
    from pipelines.explorer import check_record

    path = folder / "loop.json"
    if not path.is_file():
        raise UsageError(f"--optimization {folder}: no loop.json (a folder tlocr optimize wrote)")
    try:
        record = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        raise UsageError(f"--optimization {folder}: loop.json is not JSON") from None
    try:
        check_record(record)
    except ValueError as error:
        raise UsageError(f"--optimization {folder}: {error}") from None
    return record


def _explore(args: argparse.Namespace) -> int:
    from pipelines.explorer import Explorer, serve
    from pipelines.tracking import tracking_uri
    from pipelines.workflows.query import load_model

    options = args.options
    port = options["port"]
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise UsageError(f"--port = {port!r} is not allowed: expected an integer from 0 (any free port) to 65535")
    # Only the folder asked for: a loop.json that happens to lie in the working folder is not read.
    record = _record(Path(options["optimization"])) if options["optimization"] else None
    case = load_case(options["case"], args.set, preset=args.preset)
    try:
        surrogate = load_model(options["model"], tracking_uri(options["tracking_uri"] or None))
    except ValueError as error:
        raise UsageError(str(error)) from None
    explorer = Explorer(surrogate, case, record, options["model"])

    def ready(address: str) -> None:
        print(f"tlocr explore: {address} (loopback only; open this address, its token included; Ctrl-C stops it)",
              file=sys.stderr, flush=True)  # fmt: skip

    try:
        serve(explorer, port, ready=ready, log=(lambda line: print(line, file=sys.stderr, flush=True))
              if args.log_requests else (lambda line: None))  # fmt: skip
    except OSError as error:
        raise UsageError(f"--port {port}: cannot listen on 127.0.0.1 ({error.strerror})") from None
    except KeyboardInterrupt:
        # A verify's solve may still run in its thread, and nothing stops a solve but the end of
        # the process: end it now, rather than wait for the solve or have the interpreter's
        # shutdown pull modules from under it. The solver's caches are written atomically: a write cut
        # short leaves a hidden temporary file, never a broken entry.
        print("tlocr: interrupted", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(EXIT_INTERRUPTED)
    return EXIT_OK


def register(commands: argparse._SubParsersAction) -> None:
    """Add `tlocr explore` to the command parsers."""
    explore = commands.add_parser(
        "explore",
        help="a local web page of the surrogate's predictions, with solver verification",
        description="Serve the design explorer on http://127.0.0.1:PORT/: a slider per design variable, the "
        "predicted outputs and curves with their standard deviations, the training data's coverage, the last "
        "optimisation's Pareto front, and a button that runs the solver on the design.",
    )
    explore.add_argument("--model", metavar="URI", help="model URI or surrogate folder (env TLOCR_MODEL; default "
                                                        "models:/tlocr-surrogate@champion)")  # fmt: skip
    explore.add_argument("--tracking-uri", metavar="URI", help="MLflow tracking URI (default sqlite:///mlflow.db)")
    explore.add_argument("--port", type=int, metavar="N", help=f"port on 127.0.0.1, 0 for any free one "
                                                               f"(default {DEFAULT_PORT})")  # fmt: skip
    explore.add_argument("--optimization", metavar="DIR", help="folder of a tlocr optimize run, for its Pareto "
                                                               "front (default: none)")  # fmt: skip
    explore.add_argument("--log-requests", action="store_true", help="log every request with its server time")
    add_case_options(explore, what="the solver's verification runs")
    handler(explore, _explore, model="models:/tlocr-surrogate@champion", tracking_uri="", port=DEFAULT_PORT,
            optimization="", case=None)  # fmt: skip
