"""`tlocr explore`: a local web page to explore designs with the surrogate and verify them with the solver.

The server is Starlette on uvicorn (both come with MLflow): nothing is fetched from the internet,
and the page (``page.html``, ``page.js`` and ``page.css`` beside this module, shipped as package
data) draws its charts itself in SVG. It binds to 127.0.0.1 only. Its JSON API:

- ``GET /api/space``: the model's design variables (path, unit, low, high, default) and outputs;
- ``POST /api/predict`` ``{"design": {path: value}}``: every scalar's mean and standard deviation
  (with the text `tlocr query` prints for it), the learned curves over crank angle with their
  standard deviations, the coverage check (outside the space, far from the training designs) and
  the server's time [ms];
- ``POST /api/verify`` ``{"design": ..., "sensitivities": false}``: :func:`hifi_solver.simulate_cycle`
  of the base case with the design, its scalars and curves; with ``"sensitivities": true`` also
  the solver's derivatives of the scalars with respect to the model's variables (the run's
  tangent, about five times the solve), as the change of each scalar per a display step of each
  variable (hifi_solver.dynamics.sensitivity.display_step);
- ``GET /api/pareto``: the verified designs of the last optimisation (``loop.json`` of
  ``--optimization DIR``) on the plane of its two objectives, with its front.

The solver runs on request, so the server answers no one but the page it served
(:class:`_Guard`): a request whose ``Host`` is not ``127.0.0.1:PORT`` or ``localhost:PORT`` (a
page of another site whose name was rebound to 127.0.0.1) is refused, as is one whose ``Origin``
is another site's, an API request without the run's random token (``?token=`` of the address the
command prints, sent by the page in a header no other site's page can set) and a POST that is not
``application/json``. Starlette's TrustedHostMiddleware is not used: it ignores the port and
answers 400. One verify runs at a time (429 "busy" for the others): a solve takes a few hundred
MB. A connection must send a whole request within ``request_timeout``. Every failure is an answer
with one line, ``{"error": "..."}``. The page is served with a content security policy that
allows only its own script and style files, and may not be framed.

The functions behind the routes (:func:`predict_payload`, :func:`verify_payload`,
:func:`pareto_payload`) are pure and tested on their own; :func:`make_server` routes and guards.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import hmac
import json
import logging
import math
import secrets
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "HOST",
    "TOKEN_HEADER",
    "Explorer",
    "Served",
    "check_record",
    "make_server",
    "pareto_payload",
    "predict_payload",
    "serve",
    "verify_payload",
]

# Loopback only: the page runs the solver on request, which no one else should be able to ask.
HOST = "127.0.0.1"
# The page's files, by route: (file beside this module, content type).
FILES = {
    "/": ("page.html", "text/html; charset=utf-8"),
    "/page.js": ("page.js", "text/javascript; charset=utf-8"),
    "/page.css": ("page.css", "text/css; charset=utf-8"),
}
# The most a request body may hold [bytes]: a design is a few hundred.
MAX_BODY = 1 << 16
# The header the page sends the run's token in: a page of another site cannot set it without
# asking first (a CORS preflight, which is refused).
TOKEN_HEADER = "X-Tlocr-Token"
# How long a connection may take to send a whole request, headers and body [s].
REQUEST_TIMEOUT = 10.0
# The most connections served at once; more are answered 503 by uvicorn.
MAX_CONNECTIONS = 64
# How long a Ctrl-C waits for answers in progress before it stops the server [s].
SHUTDOWN_GRACE = 1
# The most characters of a user's value quoted back in an error.
QUOTED = 80
CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; connect-src 'self'; "
       "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")  # fmt: skip
SECURITY_HEADERS = [
    (b"content-security-policy", CSP.encode()),
    (b"x-frame-options", b"DENY"),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"cross-origin-resource-policy", b"same-origin"),
    (b"cache-control", b"no-store"),
]


@dataclass(frozen=True)
class Explorer:
    """What the page explores: the ``surrogate``, the ``base_case`` designs are set on for the
    solver, the optimisation ``record`` (loop.json, or None) and where the model came from."""

    surrogate: Any
    base_case: Any
    record: dict[str, Any] | None
    model: str


class Refusal(Exception):
    """A request answered ``status`` with the one line ``text``."""

    def __init__(self, status: int, text: str) -> None:
        super().__init__(text)
        self.status, self.text = status, text


def _quoted(value: Any) -> str:
    """``value`` as an error quotes it: its repr, cut to QUOTED characters."""
    text = repr(value)
    return text if len(text) <= QUOTED else text[: QUOTED - 3] + "..."


def _one_line(error: BaseException) -> str:
    """An error's message as one line (its first), or its kind when it has none."""
    lines = str(error).strip().splitlines()
    return lines[0][:300] if lines else type(error).__name__


def _design(explorer: Explorer, payload: Any) -> dict[str, list[float]]:
    """The design of a request as query values (every variable, each a finite number in its case range)."""
    from pipelines.workflows.query import check_values

    design = payload.get("design") if isinstance(payload, Mapping) else None
    if not isinstance(design, Mapping):
        raise ValueError('expected a JSON object {"design": {path: value, ...}}')
    for path, value in design.items():
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{_quoted(path)} = {_quoted(value)} is not allowed: expected a number")
    return check_values({str(path): [repr(value)] for path, value in design.items()})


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


def verify_case(explorer: Explorer, payload: Any) -> Any:
    """The base case with the request's design (ValueError naming what is wrong with it): checked
    before a solve is started."""
    design = {path: values[0] for path, values in _design(explorer, payload).items()}
    explorer.surrogate.design_matrix({path: [value] for path, value in design.items()})  # the model's variables
    case = explorer.base_case.replace(**design)
    if wants_sensitivities(payload):  # a variable the tangent cannot take, before the solve
        from hifi_solver.dynamics.sensitivity import check_paths

        check_paths(case, list(explorer.surrogate.space.paths))
    return case


def wants_sensitivities(payload: Mapping[str, Any]) -> bool:
    """Whether a verify request asks for the sensitivities (its optional ``"sensitivities"``: true or false)."""
    wanted = payload.get("sensitivities", False)
    if not isinstance(wanted, bool):
        raise ValueError(f"sensitivities = {_quoted(wanted)} is not allowed: expected true or false")
    return wanted


def solved_payload(explorer: Explorer, case: Any, simulate: Callable[..., Any] | None = None, *,
                   sensitivities: bool = False) -> dict[str, Any]:  # fmt: skip
    """``simulate`` (default simulate_cycle) of ``case``: its scalars and curves, JSON-ready; with
    ``sensitivities`` (``simulate`` then called with the model's variables as its
    ``sensitivities``) also each scalar's change per the display step of each variable."""
    import numpy as np

    from hifi_solver import outputs
    from pipelines.workflows.query import shown_text

    if simulate is None:
        from hifi_solver import simulate_cycle as simulate
    started = time.perf_counter()
    paths = list(explorer.surrogate.space.paths)
    result = simulate(case, sensitivities=paths) if sensitivities else simulate(case)
    names = [name for name in explorer.surrogate.scalar_names if name in result.scalars]
    scalars = {name: {"value": float(result.scalars[name]), "text": shown_text(name, float(result.scalars[name]))}
               for name in names}  # fmt: skip
    curves = {}
    for name in explorer.surrogate.curve_names:
        values = np.asarray(result.curves[name], float) * outputs.display(name, curve=True)[1]
        curves[name] = [v if math.isfinite(v) else None for v in values.tolist()]
    answer = {"converged": bool(result.converged), "reason": result.reason, "scalars": scalars, "curves": curves,
              "crank_angle_deg": np.asarray(result.curves["crank_angle_deg"], float).tolist(),
              "seconds": time.perf_counter() - started}  # fmt: skip
    if sensitivities and result.sensitivities is not None:
        answer["sensitivities"] = _sensitivity_rows(case, result.sensitivities, paths, names)
    return answer


def _sensitivity_rows(case: Any, found: Any, paths: list[str], names: list[str]) -> dict[str, Any]:
    """The page's table of the derivatives ``found`` (hifi_solver.results.Sensitivities): for each
    variable its display step and each scalar's change per that step (value [SI] and text, or None)."""
    from hifi_solver.dynamics.sensitivity import display_step
    from pipelines.workflows.query import shown_text

    rows = []
    for path in paths:
        step, label = display_step(case, path)
        changes = {}
        for name in names:
            change = found.derivatives[path][name] * step
            changes[name] = {"value": change, "text": shown_text(name, change)} if math.isfinite(change) else None
        rows.append({"path": path, "step": step, "label": label, "changes": changes})
    return {"rows": rows, "scalars": names, "failures": dict(found.failures), "method": found.method}


def verify_payload(explorer: Explorer, payload: Mapping[str, Any],
                   simulate: Callable[..., Any] | None = None) -> dict[str, Any]:  # fmt: skip
    """The solver's answer for one design: ``simulate`` (default simulate_cycle) of the base case
    with it, with the sensitivities if the request asks for them."""
    return solved_payload(explorer, verify_case(explorer, payload), simulate,
                          sensitivities=wants_sensitivities(payload))  # fmt: skip


def _json_kind(value: Any) -> str:
    """What a JSON value is, in JSON's words (an array, a number, null)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true/false"
    if isinstance(value, int | float):
        return "a number"
    return {str: "a string", list: "an array"}.get(type(value), "an object")


def _finite(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value)


def check_record(record: Any) -> list[Any]:
    """The objectives (pipelines.optimization.problem.Objective) of an optimisation record (the
    content of a loop.json), once it is known that the Pareto chart can draw it; ValueError in one
    line saying what it lacks. Every objective must be a registered output (hifi_solver.outputs),
    every design one the loop wrote (read as the loop reads it: pipelines.optimization.record) and
    every feasible one must have a finite value of each objective."""
    from hifi_solver import outputs
    from pipelines.optimization.problem import Objective

    if not isinstance(record, Mapping):
        raise ValueError(f"loop.json holds {_json_kind(record)}, not an optimisation record (expected an object "
                         "with settings and rounds, as tlocr optimize writes)")  # fmt: skip
    settings, rounds = record.get("settings"), record.get("rounds")
    entries = settings.get("objectives") if isinstance(settings, Mapping) else None
    if not isinstance(entries, list) or not entries:
        raise ValueError("loop.json has no settings.objectives list: not a record tlocr optimize wrote")
    if not isinstance(rounds, list):
        raise ValueError("loop.json has no rounds list: not a record tlocr optimize wrote")
    objectives = []
    for entry in entries:
        name = entry.get("name") if isinstance(entry, Mapping) else entry
        direction = entry.get("direction") if isinstance(entry, Mapping) else None
        if not isinstance(name, str) or not (direction is None or isinstance(direction, str)):
            raise ValueError(f"loop.json objective {_quoted(entry)} is not allowed: expected an output's name")
        if not isinstance(entry, Mapping):  # the command line's form, NAME, min:NAME or max:NAME
            try:
                name = Objective.parse(name).name
            except ValueError:
                raise ValueError(f"loop.json objective {_quoted(entry)} is not allowed: expected NAME, min:NAME "
                                 "or max:NAME") from None  # fmt: skip
        if name not in outputs.SCALAR_REGISTRY:
            raise ValueError(f"loop.json objective {_quoted(name)} is not allowed: expected one of "
                             f"{', '.join(outputs.SCALAR_REGISTRY)}")  # fmt: skip
        objectives.append(Objective(name, direction) if isinstance(entry, Mapping) else Objective.parse(entry))
    from pipelines.optimization.record import round_designs

    try:
        verified = round_designs(record)  # the loop's own reader: each design typed, a damaged one named
    except ValueError as error:
        raise ValueError(f"loop.json: {error}") from None
    for number, designs in enumerate(verified):
        for index, design in enumerate(designs):
            values = design.verdict.objectives
            missing = [o.name for o in objectives if design.verdict.feasible and not _finite(values.get(o.name))]
            if missing:
                raise ValueError(f"loop.json round {number} design {index} is feasible but lacks a finite "
                                 f"{', '.join(missing)}")  # fmt: skip
    return objectives


def pareto_payload(explorer: Explorer) -> dict[str, Any]:
    """The last optimisation's verified designs on its first two objectives, and which are on the front."""
    import numpy as np

    from pipelines.optimization.pareto import non_dominated
    from pipelines.optimization.record import history

    record = explorer.record
    if record is None:
        return {"available": False, "reason": "no optimisation record (tlocr explore --optimization DIR)"}
    try:
        objectives = check_record(record)
    except ValueError as error:
        return {"available": False, "reason": str(error)}
    if len(objectives) < 2:
        return {"available": False, "reason": "the optimisation had one objective"}
    first, second = objectives[:2]
    designs = [design for design in history(record) if design.verdict.feasible]
    points = np.array([[d.verdict.objectives[first.name], d.verdict.objectives[second.name]] for d in designs], float)
    points = points.reshape(-1, 2)
    on_front = non_dominated(points * [first.sign, second.sign]) if len(points) else np.zeros(0, bool)
    return {"available": True, "x": first.name, "y": second.name,
            "points": [{"x": float(x), "y": float(y), "front": bool(f)}
                       for (x, y), f in zip(points, on_front, strict=True)]}  # fmt: skip


# -- the server ---------------------------------------------------------------------------------


def _answer(status: int, payload: Any) -> Any:
    """A JSON answer; a value that is not finite (a failed solve's scalar, a curve's gap) is null."""
    from starlette.responses import JSONResponse

    from hifi_solver.files import json_safe

    return JSONResponse(json_safe(payload), status_code=status)


class _Guard:
    """ASGI middleware in front of every route: refuses what only another site's page, a rebound
    name or a tool other than the page would send (module docstring), adds the security headers
    to every answer and logs each request with its status and server time."""

    def __init__(self, app: Any, *, port: int, token: str, log: Callable[[str], None]) -> None:
        self.app, self.token, self.log = app, token, log
        self.hosts = (f"127.0.0.1:{port}", f"localhost:{port}")

    def refusal(self, scope: Mapping[str, Any]) -> Refusal | None:
        from starlette.datastructures import Headers

        headers = Headers(scope=scope)
        hosts = headers.getlist("host")
        if len(hosts) != 1 or hosts[0] not in self.hosts:
            return Refusal(403, f"Host {_quoted(', '.join(hosts))} is not allowed: expected {' or '.join(self.hosts)} "
                                "(the explorer answers its own address only)")  # fmt: skip
        origin = headers.get("origin")
        if origin is not None and origin != f"http://{hosts[0]}":
            return Refusal(403, f"Origin {_quoted(origin)} is not allowed: expected http://{hosts[0]} "
                                "(the explorer answers its own page only)")  # fmt: skip
        if not scope["path"].startswith("/api/"):
            return None
        site = headers.get("sec-fetch-site")
        if site is not None and site not in ("same-origin", "none"):
            return Refusal(403, f"Sec-Fetch-Site {_quoted(site)} is not allowed: the explorer answers its own page "
                                "only")  # fmt: skip
        if not hmac.compare_digest(headers.get(TOKEN_HEADER, "").encode(), self.token.encode()):
            return Refusal(403, "missing or wrong token: open the address tlocr explore printed (it ends in "
                                "?token=...)")  # fmt: skip
        if scope["method"] == "POST":
            kind = headers.get("content-type", "")
            if kind.split(";")[0].strip().lower() != "application/json":
                return Refusal(415, f"Content-Type {_quoted(kind)} is not allowed: expected application/json")
        return None

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":  # lifespan is off and websockets are none: nothing else comes
            await self.app(scope, receive, send)
            return
        started, status = time.perf_counter(), [0]

        async def secured(message: Any) -> None:
            if message["type"] == "http.response.start":
                status[0] = message["status"]
                message = {**message, "headers": [*message.get("headers", []), *SECURITY_HEADERS]}
            await send(message)

        refusal = self.refusal(scope)
        if refusal is not None:
            await _answer(refusal.status, {"error": refusal.text})(scope, receive, secured)
        else:
            await self.app(scope, receive, secured)
        self.log(f"{scope['method']} {scope['path']}: {status[0]} in {1e3 * (time.perf_counter() - started):.1f} ms")


async def _body(request: Any, timeout: float) -> Any:
    """The request's JSON body, within ``timeout`` [s] (a Refusal saying why not: too large, too slow,
    not JSON, too deep)."""
    too_large = Refusal(413, f"a request body over {MAX_BODY} bytes is not allowed")
    length = request.headers.get("content-length", "0")
    if not length.isdigit() or int(length) > MAX_BODY:
        raise too_large
    chunks, size = [], 0
    try:
        async with asyncio.timeout(timeout):
            async for chunk in request.stream():
                size += len(chunk)
                if size > MAX_BODY:  # a chunked body, which states no length
                    raise too_large
                chunks.append(chunk)
    except TimeoutError:
        raise Refusal(408, f"the request body did not arrive within {timeout:g} s") from None
    try:
        return json.loads(b"".join(chunks))
    except RecursionError:
        raise Refusal(400, "the request body is not allowed: JSON nested too deeply") from None
    except ValueError:  # not JSON, or not UTF-8
        raise Refusal(400, 'the request body is not JSON: expected {"design": {path: value, ...}}') from None


def _routes(explorer: Explorer, log: Callable[[str], None], request_timeout: float) -> list[Any]:
    """The page's files and the API's routes, each answering every failure in one line."""
    from starlette.routing import Route

    files = {route: (Path(__file__).with_name(name).read_bytes(), kind) for route, (name, kind) in FILES.items()}
    space_payload = _space_payload(explorer)

    async def predict(request: Any) -> Any:
        from starlette.concurrency import run_in_threadpool

        answer = await run_in_threadpool(predict_payload, explorer, await _body(request, request_timeout))
        log(f"POST /api/predict: computed in {answer['server_ms']:.1f} ms")
        return answer

    async def space(request: Any) -> Any:
        return space_payload

    async def pareto(request: Any) -> Any:
        return pareto_payload(explorer)

    verify = _verifier(explorer, request_timeout)
    return [
        *(Route(route, _page(*files[route]), methods=["GET"]) for route in files),
        Route("/api/space", _endpoint(space, "the model's space could not be given", log), methods=["GET"]),
        Route("/api/pareto", _endpoint(pareto, "the optimisation record could not be drawn", log), methods=["GET"]),
        Route("/api/predict", _endpoint(predict, "the surrogate failed on this design", log), methods=["POST"]),
        Route("/api/verify", _endpoint(verify, "the solver failed on this design", log), methods=["POST"]),
    ]


def _space_payload(explorer: Explorer) -> dict[str, Any]:
    """What ``GET /api/space`` answers: the model, its design variables and its outputs."""
    return {"model": explorer.model,
            "variables": [{"path": v.path, "unit": v.unit, "low": v.low, "high": v.high, "default": v.default}
                          for v in explorer.surrogate.space.variables],
            "scalars": list(explorer.surrogate.scalar_names),
            "curves": list(explorer.surrogate.curve_names)}  # fmt: skip


def _verifier(explorer: Explorer, request_timeout: float) -> Callable[[Any], Any]:
    """The ``POST /api/verify`` handler: the solve of the design on a thread of its own, one at a time."""
    busy = threading.Lock()  # held while a verify's solve runs: one at a time

    async def verify(request: Any) -> Any:
        body = await _body(request, request_timeout)
        case = verify_case(explorer, body)
        with_sensitivities = wants_sensitivities(body)
        if not busy.acquire(blocking=False):
            raise Refusal(429, "busy: the solver is verifying another design; try again when it is done")
        done: concurrent.futures.Future = concurrent.futures.Future()
        done.set_running_or_notify_cancel()  # so that a cancelled request leaves the solve's answer to it alone

        def solve() -> None:
            try:
                result, error = solved_payload(explorer, case, sensitivities=with_sensitivities), None
            except BaseException as failure:
                result, error = None, failure
            busy.release()  # before the answer: a page that asks again at once is not told "busy"
            if error is None:
                done.set_result(result)
            else:
                done.set_exception(error)

        # A daemon thread: nothing interrupts a solve, and a Ctrl-C must not wait for one to end.
        try:
            threading.Thread(target=solve, name="tlocr-verify", daemon=True).start()
        except BaseException:  # no thread to be had: the solver is not left busy for good
            busy.release()
            raise
        return await asyncio.wrap_future(done)

    return verify


def _endpoint(make: Callable[[Any], Any], failure: str, log: Callable[[str], None]) -> Callable[[Any], Any]:
    """A route answering ``make``'s payload as JSON, and every failure as one line (``failure`` says what failed)."""
    from starlette.requests import ClientDisconnect
    from starlette.responses import Response

    async def answer(request: Any) -> Any:
        try:
            return _answer(200, await make(request))
        except Refusal as refusal:
            return _answer(refusal.status, {"error": refusal.text})
        except ClientDisconnect:  # no one to answer; uvicorn drops what is sent
            return Response(status_code=400)
        except ValueError as error:  # the design, or the case it makes: the user's input
            return _answer(400, {"error": _one_line(error)})
        except Exception as error:
            log(f"{request.method} {request.url.path}: {failure}: {type(error).__name__}: {_one_line(error)}\n"
                + "".join(traceback.format_exception(error)).rstrip())  # fmt: skip
            return _answer(500, {"error": f"{failure} ({type(error).__name__}); tlocr explore --log-requests "
                                          "logs what went wrong"})  # fmt: skip

    return answer


def _page(body: bytes, kind: str) -> Callable[[Any], Any]:
    """A route answering one of the page's files, ``body`` of content type ``kind``."""
    from starlette.responses import Response

    async def answer(request: Any) -> Any:
        return Response(body, headers={"content-type": kind})

    return answer


def _protocol(request_timeout: float) -> type:
    """uvicorn's HTTP/1.1 protocol, closing a connection that has not sent a whole request within
    ``request_timeout`` [s] of opening or of its last answer. uvicorn's own keep-alive timer stops
    at the first byte received, so a client that sends half a request and then nothing would hold
    its connection for ever."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class TimedH11Protocol(H11Protocol):
        request_timer: asyncio.TimerHandle | None = None

        def _arm(self) -> None:
            if self.request_timer is not None:
                self.request_timer.cancel()
            self.request_timer = self.loop.call_later(request_timeout, self._expire)

        def _expire(self) -> None:
            waiting = self.cycle is None or self.cycle.response_complete  # no request in progress
            if waiting and not self.transport.is_closing():
                self.transport.close()

        def connection_made(self, transport: Any) -> None:
            super().connection_made(transport)
            self._arm()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._arm()

        def connection_lost(self, exc: Exception | None) -> None:
            if self.request_timer is not None:
                self.request_timer.cancel()
            super().connection_lost(exc)

    return TimedH11Protocol


class _Forward(logging.Handler):
    """uvicorn's warnings and errors, as one line each, to the explorer's log."""

    def __init__(self, log: Callable[[str], None]) -> None:
        super().__init__(logging.WARNING)
        self.forward = log

    def emit(self, record: logging.LogRecord) -> None:
        error = record.exc_info[1] if record.exc_info else None
        self.forward(f"server: {record.getMessage().strip()}" + (f" ({type(error).__name__})" if error else ""))


@dataclass(frozen=True)
class Served:
    """A server made by :func:`make_server`: run it with ``server.run(sockets=[socket])``; the page
    is at ``address`` (with the run's ``token``)."""

    server: Any
    socket: socket.socket
    address: str
    token: str


def make_server(explorer: Explorer, port: int = 0, *, log: Callable[[str], None] | None = None,
                token: str | None = None, request_timeout: float = REQUEST_TIMEOUT) -> Served:  # fmt: skip
    """The explorer's server, listening on 127.0.0.1:``port`` (0: a free port) with a random token
    (or ``token``); OSError when the port cannot be had. ``log`` gets one line per request."""
    import uvicorn
    from starlette.applications import Starlette
    from starlette.middleware import Middleware

    log = log or (lambda line: None)
    # The first prediction of a process pays the query path's imports and the model's first pass
    # (up to a few tens of ms): paid here, before the address is told, so that the first slider
    # move is answered as fast as the next.
    predict_payload(explorer, {"design": {v.path: v.default for v in explorer.surrogate.space.variables}})
    listening = socket.create_server((HOST, port))  # listening already: a client never finds it closed
    port = listening.getsockname()[1]
    token = token or secrets.token_urlsafe(24)
    guard = Middleware(_Guard, port=port, token=token, log=log)
    app = Starlette(routes=_routes(explorer, log, request_timeout), middleware=[guard])
    for name in ("uvicorn.error", "uvicorn.asgi"):
        logger = logging.getLogger(name)
        logger.handlers, logger.propagate = [_Forward(log)], False
    config = uvicorn.Config(app, http=_protocol(request_timeout), ws="none", lifespan="off", loop="asyncio",
                            log_config=None, access_log=False, server_header=False, proxy_headers=False,
                            timeout_keep_alive=5, limit_concurrency=MAX_CONNECTIONS,
                            timeout_graceful_shutdown=SHUTDOWN_GRACE)  # fmt: skip
    return Served(uvicorn.Server(config), listening, f"http://{HOST}:{port}/?token={token}", token)


def serve(explorer: Explorer, port: int = 0, *, log: Callable[[str], None] | None = None,
          ready: Callable[[str], None] | None = None) -> None:  # fmt: skip
    """Serve the page on http://127.0.0.1:``port``/ (0: a free port) until interrupted; ``ready``
    is told the page's address (with its token) once the server listens. A Ctrl-C ends it with
    KeyboardInterrupt once the answers in progress are given (at most SHUTDOWN_GRACE seconds)."""
    log = log or (lambda line: print(line, file=sys.stderr, flush=True))
    served = make_server(explorer, port, log=log)
    (ready or log)(served.address)
    served.server.run(sockets=[served.socket])
