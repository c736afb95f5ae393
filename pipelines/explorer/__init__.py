"""`tlocr explore`: a local web page to explore designs with the surrogate and verify them with the solver.

The server is the standard library's ``http.server``: no web framework, nothing fetched from the
internet, and the page (``page.html`` beside this module, shipped as package data) draws its
charts itself in SVG. It binds to 127.0.0.1 only. Its JSON API:

- ``GET /api/space``: the model's design variables (path, unit, low, high, default) and outputs;
- ``POST /api/predict`` ``{"design": {path: value}}``: every scalar's mean and standard deviation
  (with the text `tlocr query` prints for it), the learned curves over crank angle with their
  standard deviations, the coverage check (outside the space, far from the training designs) and
  the server's time [ms];
- ``POST /api/verify`` ``{"design": ...}``: :func:`hifi_solver.simulate_cycle` of the base case
  with the design, its scalars and curves;
- ``GET /api/pareto``: the verified designs of the last optimisation (``loop.json`` of
  ``--optimization DIR``) on the plane of its two objectives, with its front.

The functions behind the routes (:func:`predict_payload`, :func:`verify_payload`,
:func:`pareto_payload`) are pure and tested on their own; :func:`serve` only routes.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

__all__ = ["HOST", "Explorer", "pareto_payload", "predict_payload", "serve", "verify_payload"]

# Loopback only: the page runs the solver on request, which no one else should be able to ask.
HOST = "127.0.0.1"
PAGE = Path(__file__).with_name("page.html")
# The most a request body may hold [bytes]: a design is a few hundred.
MAX_BODY = 1 << 16


@dataclass(frozen=True)
class Explorer:
    """What the page explores: the ``surrogate``, the ``base_case`` designs are set on for the
    solver, the optimisation ``record`` (loop.json, or None) and where the model came from."""

    surrogate: Any
    base_case: Any
    record: dict[str, Any] | None
    model: str


def _design(explorer: Explorer, payload: Mapping[str, Any]) -> dict[str, list[float]]:
    """The design of a request as query values (every variable, each a finite number in its case range)."""
    from pipelines.workflows.query import check_values

    design = payload.get("design")
    if not isinstance(design, Mapping):
        raise ValueError('expected {"design": {path: value, ...}}')
    return check_values({str(path): [str(value)] for path, value in design.items()})


def predict_payload(explorer: Explorer, payload: Mapping[str, Any]) -> dict[str, Any]:
    """The surrogate's answer for one design (module docstring), as JSON-ready values."""
    from hifi_solver import outputs
    from pipelines.workflows.query import predict_finite, shown_text

    started = time.perf_counter()
    surrogate = explorer.surrogate
    values = surrogate.design_matrix(_design(explorer, payload))
    prediction = predict_finite(surrogate, values, curves=True)
    scalars = {}
    for name in surrogate.scalar_names:
        mean, std = float(prediction.mean[name][0]), float(prediction.std[name][0])
        label, _, unit = outputs.display(name)
        scalars[name] = {"mean": mean, "std": std, "text": shown_text(name, mean), "std_text": shown_text(name, std),
                         "label": label, "unit": unit}  # fmt: skip
    curves = {}
    for name in surrogate.curve_names:
        label, scale, unit = outputs.display(name, curve=True)
        mean, std = prediction.curve_mean[name][0] * scale, prediction.curve_std[name][0] * scale
        curves[name] = {"mean": mean.tolist(), "std": std.tolist(), "label": label, "unit": unit}
    check = surrogate.check_domain(values)
    coverage = {"distance": float(check.distance[0]), "threshold": float(check.threshold),
                "far": bool(check.far[0]), "outside": list(check.violations)}  # fmt: skip
    return {"scalars": scalars, "curves": curves, "crank_angle_deg": surrogate.crank_angle_deg.tolist(),
            "coverage": coverage, "server_ms": 1e3 * (time.perf_counter() - started)}  # fmt: skip


def verify_payload(explorer: Explorer, payload: Mapping[str, Any],
                   simulate: Callable[[Any], Any] | None = None) -> dict[str, Any]:  # fmt: skip
    """The solver's answer for one design: ``simulate`` (default simulate_cycle) of the base case with it."""
    import numpy as np

    from hifi_solver import outputs
    from pipelines.workflows.query import shown_text

    design = {path: values[0] for path, values in _design(explorer, payload).items()}
    explorer.surrogate.design_matrix({path: [value] for path, value in design.items()})  # the model's variables
    case = explorer.base_case.replace(**design)
    if simulate is None:
        from hifi_solver import simulate_cycle as simulate
    started = time.perf_counter()
    result = simulate(case)
    scalars = {name: {"value": float(result.scalars[name]), "text": shown_text(name, float(result.scalars[name]))}
               for name in explorer.surrogate.scalar_names if name in result.scalars}  # fmt: skip
    curves = {}
    for name in explorer.surrogate.curve_names:
        values = np.asarray(result.curves[name], float) * outputs.display(name, curve=True)[1]
        curves[name] = [v if math.isfinite(v) else None for v in values.tolist()]
    return {"converged": bool(result.converged), "reason": result.reason, "scalars": scalars, "curves": curves,
            "crank_angle_deg": np.asarray(result.curves["crank_angle_deg"], float).tolist(),
            "seconds": time.perf_counter() - started}  # fmt: skip


def pareto_payload(explorer: Explorer) -> dict[str, Any]:
    """The last optimisation's verified designs on its first two objectives, and which are on the front."""
    import numpy as np

    from pipelines.workflows.search import Objective, non_dominated

    record = explorer.record
    if not record:
        return {"available": False, "reason": "no optimisation record (tlocr explore --optimization DIR)"}
    objectives = [Objective(**o) if isinstance(o, Mapping) else Objective.parse(str(o))
                  for o in record["settings"]["objectives"]]  # fmt: skip
    if len(objectives) < 2:
        return {"available": False, "reason": "the optimisation had one objective"}
    first, second = objectives[:2]
    designs = [d for r in record["rounds"] for d in r["designs"] if d["verified"].get("feasible")]
    points = np.array([[d["verified"][first.name], d["verified"][second.name]] for d in designs]).reshape(-1, 2)
    on_front = non_dominated(points * [first.sign, second.sign]) if len(points) else np.zeros(0, bool)
    return {"available": True, "x": first.name, "y": second.name,
            "points": [{"x": float(x), "y": float(y), "front": bool(f)}
                       for (x, y), f in zip(points, on_front, strict=True)]}  # fmt: skip


def _json_body(handler: BaseHTTPRequestHandler) -> dict[str, Any]:
    length = int(handler.headers.get("Content-Length") or 0)
    if not 0 < length <= MAX_BODY:
        raise ValueError(f"a request body of {length} bytes is not allowed: 1 to {MAX_BODY}")
    body = json.loads(handler.rfile.read(length))
    if not isinstance(body, dict):
        raise ValueError("expected a JSON object")
    return body


def _handler(explorer: Explorer, log: Callable[[str], None]) -> type[BaseHTTPRequestHandler]:
    space = explorer.surrogate.space
    space_payload = {"model": explorer.model,
                     "variables": [{"path": v.path, "unit": v.unit, "low": v.low, "high": v.high, "default": v.default}
                                   for v in space.variables],
                     "scalars": list(explorer.surrogate.scalar_names),
                     "curves": list(explorer.surrogate.curve_names)}  # fmt: skip

    class Handler(BaseHTTPRequestHandler):
        server_version = "tlocr-explore"

        def log_message(self, format: str, *args: Any) -> None:
            pass  # one line per answered request is logged below instead

        def _send(self, status: HTTPStatus, body: bytes, kind: str) -> None:
            self.send_response(status)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _answer(self, make: Callable[[], Any]) -> None:
            started = time.perf_counter()
            try:
                status, payload = HTTPStatus.OK, make()
            except (ValueError, KeyError) as error:  # the request's design: the user's input
                status, payload = HTTPStatus.BAD_REQUEST, {"error": str(error).strip("'\"")}
            body = json.dumps(payload, allow_nan=False).encode()
            self._send(status, body, "application/json")
            log(f"{self.command} {self.path}: {status.value} in {1e3 * (time.perf_counter() - started):.1f} ms")

        def do_GET(self) -> None:
            if self.path in ("/", "/index.html"):
                self._send(HTTPStatus.OK, PAGE.read_bytes(), "text/html; charset=utf-8")
            elif self.path == "/api/space":
                self._answer(lambda: space_payload)
            elif self.path == "/api/pareto":
                self._answer(lambda: pareto_payload(explorer))
            else:
                self._send(HTTPStatus.NOT_FOUND, b"not found", "text/plain")

        def do_POST(self) -> None:
            routes = {"/api/predict": predict_payload, "/api/verify": verify_payload}
            if self.path not in routes:
                self._send(HTTPStatus.NOT_FOUND, b"not found", "text/plain")
                return
            self._answer(lambda: routes[self.path](explorer, _json_body(self)))

    return Handler


def serve(explorer: Explorer, port: int = 0, *, log: Callable[[str], None] | None = None,
          ready: Callable[[str], None] | None = None) -> None:  # fmt: skip
    """Serve the page on http://127.0.0.1:``port``/ (0: a free port) until interrupted; ``ready``
    is told the address once the server listens."""
    log = log or (lambda line: print(line, file=sys.stderr, flush=True))
    with ThreadingHTTPServer((HOST, port), _handler(explorer, log)) as server:
        address = f"http://{HOST}:{server.server_address[1]}/"
        (ready or log)(address)
        server.serve_forever()
