"""`tlocr explore`: the design explorer page, served on 127.0.0.1 (pipelines.explorer)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pipelines.cli._common import EXIT_OK, UsageError, add_case_options, handler, load_case

DEFAULT_PORT = 8765


def _record(folder: Path) -> dict:
    """The loop record of a `tlocr optimize` folder, or a UsageError saying why there is none."""
    path = folder / "loop.json"
    if not path.is_file():
        raise UsageError(f"--optimization {folder}: no loop.json (a folder tlocr optimize wrote)")
    try:
        return json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise UsageError(f"--optimization {folder}: loop.json is not JSON") from None


def _explore(args: argparse.Namespace) -> int:
    from pipelines.explorer import Explorer, serve
    from pipelines.tracking import tracking_uri
    from pipelines.workflows.query import load_model

    options = args.options
    port = options["port"]
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise UsageError(f"--port = {port!r} is not allowed: expected an integer from 0 (any free port) to 65535")
    folder = options["optimization"] or ("results/optimize" if Path("results/optimize/loop.json").is_file() else "")
    record = _record(Path(folder)) if folder else None
    case = load_case(options["case"], args.set)
    try:
        surrogate = load_model(options["model"], tracking_uri(options["tracking_uri"] or None))
    except ValueError as error:
        raise UsageError(str(error)) from None
    explorer = Explorer(surrogate, case, record, options["model"])

    def ready(address: str) -> None:
        print(f"tlocr explore: {address} (loopback only; Ctrl-C stops it)", file=sys.stderr, flush=True)

    try:
        serve(explorer, port, ready=ready, log=(lambda line: print(line, file=sys.stderr, flush=True))
              if args.log_requests else (lambda line: None))  # fmt: skip
    except OSError as error:
        raise UsageError(f"--port {port}: cannot listen on 127.0.0.1 ({error.strerror})") from None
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
                                                               "front (default results/optimize if there)")  # fmt: skip
    explore.add_argument("--log-requests", action="store_true", help="log every request with its server time")
    add_case_options(explore, what="the solver's verification runs")
    handler(explore, _explore, model="models:/tlocr-surrogate@champion", tracking_uri="", port=DEFAULT_PORT,
            optimization="", case=None)  # fmt: skip
