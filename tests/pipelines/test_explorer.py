"""`tlocr explore`: its answers are `tlocr query`'s and `simulate_cycle`'s, it listens on loopback only,
the page works in a real browser (headless Chromium: slider, prediction, verify, screenshot), and it
answers no one else (issue 29): not another site's page, not a name rebound to 127.0.0.1, not a
request without the run's token; one verify at a time, every failure an answer in one line, and
every text from the server drawn as text."""

from __future__ import annotations

import http.client
import http.server
import json
import math
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import pipelines.explorer
from dataset.design_space import default_design_space
from pipelines.cli import main
from pipelines.explorer import (
    TOKEN_HEADER,
    Explorer,
    Served,
    check_record,
    make_server,
    pareto_payload,
    predict_payload,
    verify_payload,
)
from pipelines.optimization.record import LoopDesign, Proposal, Solve, Verdict
from pipelines.workflows.query import shown_text
from surrogate.predictor import Surrogate
from surrogate.testing import synthetic_simulate, write_synthetic_store
from tests._browser import Browser, find_chromium
from tests.support import SMALL, small_case

# The page must answer a slider move within this (issue 21), measured by the server.
SLIDER_MS = 100.0
# The server's base case for verification: the cycle tests' small one, whose tables they build
# (the default liner's would cost the suite their 80 s first build).
SMALL_SET = [item for path, value in SMALL.items() for item in ("--set", f"{path}={value}")]


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    """A small surrogate of a synthetic store (no tuning, few epochs: the page, not the fit, is tested)."""
    root = tmp_path_factory.mktemp("explorer")
    write_synthetic_store(root / "store", 120, seed=7)
    argv = ["train", "--data", str(root / "store"), "--hpo-trials", "0", "--no-baseline", "--max-epochs", "60",
            "--out", str(root / "train"), "--tracking-uri", f"sqlite:///{root / 'mlflow.db'}", "--json"]  # fmt: skip
    assert main(argv) == 0
    return root / "train" / "surrogate"


def _defaults() -> dict[str, float]:
    return {v.path: v.default for v in default_design_space().variables}


def _query_text(model: Path, design: dict[str, float], capsys) -> str:
    """The FMEP `tlocr query` prints for ``design`` (its text, as printed)."""
    capsys.readouterr()
    assert main(["query", "--model", str(model), *[f"{p}={v!r}" for p, v in design.items()]]) == 0
    line = next(line for line in capsys.readouterr().out.splitlines() if "FMEP total" in line)
    return line.split()[2]


def _explorer(model: Path, record=None) -> Explorer:
    from hifi_solver.case import default_case

    return Explorer(Surrogate.load(model), default_case(), record, str(model))


def test_the_prediction_is_the_querys(model, capsys):
    explorer = _explorer(model)
    design = _defaults() | {"ring.expander_load": 1100.0}
    answer = predict_payload(explorer, {"design": design})
    assert answer["scalars"]["fmep_total"]["text"] == _query_text(model, design, capsys)
    assert set(answer["curves"]) == set(explorer.surrogate.curve_names)
    assert len(answer["curves"]["friction_total"]["mean"]) == len(answer["crank_angle_deg"])
    assert not answer["coverage"]["far"]
    assert not answer["coverage"]["outside"]
    far = predict_payload(explorer, {"design": _defaults() | {"ring.expander_load": 3000.0}})
    assert far["coverage"]["outside"]
    assert far["coverage"]["far"]
    with pytest.raises(ValueError, match=r"ring\.expander_load"):
        predict_payload(explorer, {"design": _defaults() | {"ring.expander_load": -1.0}})
    with pytest.raises(ValueError, match="missing design variable"):
        predict_payload(explorer, {"design": {"ring.expander_load": 700.0}})


def test_verify_runs_the_solver_on_the_design(model):
    seen = []

    def simulate(case):
        seen.append(case)
        return synthetic_simulate(case)

    design = _defaults() | {"ring.land_width_upper": 0.3e-3}
    answer = verify_payload(_explorer(model), {"design": design}, simulate=simulate)
    assert seen[0].ring.land_width_upper == 0.3e-3
    expected = synthetic_simulate(seen[0]).scalars["fmep_total"]
    assert answer["scalars"]["fmep_total"] == {"value": expected, "text": shown_text("fmep_total", expected)}


def test_verify_with_sensitivities_shows_the_solvers_derivatives(model):
    # The page's table: each scalar's change per the display step of each variable, from the
    # verified run's tangent (the same computation as simulate_cycle's sensitivities).
    from hifi_solver.dynamics.sensitivity import display_step, tangent_sensitivities

    explorer = Explorer(Surrogate.load(model), small_case(), None, str(model))
    design = _defaults() | {"ring.land_width_upper": 0.3e-3}
    answer = verify_payload(explorer, {"design": design, "sensitivities": True})
    assert answer["converged"]
    table = answer["sensitivities"]
    assert [row["path"] for row in table["rows"]] == list(explorer.surrogate.space.paths)
    assert "tangent" in table["method"]
    assert not table["failures"]
    case = small_case(**design)
    found = tangent_sensitivities(case, list(explorer.surrogate.space.paths))
    for row in table["rows"]:
        step, label = display_step(case, row["path"])
        assert (row["step"], row["label"]) == (step, label)
        change = found.derivatives[row["path"]]["fmep_total"] * step
        assert row["changes"]["fmep_total"] == {"value": change, "text": shown_text("fmep_total", change)}
    plain = verify_payload(explorer, {"design": design})
    assert "sensitivities" not in plain
    assert plain["scalars"] == answer["scalars"]  # the run itself is the same
    with pytest.raises(ValueError, match=r"sensitivities = 'yes' is not allowed: expected true or false"):
        verify_payload(explorer, {"design": design, "sensitivities": "yes"})

    # A model with a variable the tangent cannot take (a field the surface tables are built from)
    # is refused before any solve.
    class WithTableField:
        def __init__(self, surrogate):
            self._surrogate = surrogate
            self.space = SimpleNamespace(paths=[*surrogate.space.paths, "surface.rpk"])

        def __getattr__(self, name):
            return getattr(self._surrogate, name)

    def never(*args, **kwargs):
        raise AssertionError("solved")

    hostile = Explorer(WithTableField(explorer.surrogate), small_case(), None, str(model))
    with pytest.raises(ValueError, match=r"paths: surface\.rpk is not allowed: the surface tables"):
        verify_payload(hostile, {"design": design, "sensitivities": True}, simulate=never)


def test_the_pareto_front_of_an_optimisation_record(model):
    verified = [
        {"feasible": True, "fmep_total": x, "oil_left_downstroke": y} for x, y in ((1, 3), (2, 2), (3, 1), (3, 3))
    ]
    verified.append({"feasible": False, "fmep_total": 0, "oil_left_downstroke": 0})  # infeasible: never on the front
    objectives = [
        {"name": "fmep_total", "direction": "minimize"},
        {"name": "oil_left_downstroke", "direction": "minimize"},
    ]
    front = pareto_payload(_explorer(model, _record(objectives, verified)))
    assert [p["front"] for p in front["points"]] == [True, True, True, False]
    assert not pareto_payload(_explorer(model))["available"]


def _listening_addresses(port: int) -> set[str]:
    """The local addresses of the sockets listening on ``port`` (from /proc/net/tcp and tcp6)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, hex_port = local.rsplit(":", 1)
            if state == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
                found.add(address)
    return found


@pytest.fixture
def server(model, tmp_path):
    """`tlocr explore` as a user starts it (any free port, every request logged with its time)."""
    log = (tmp_path / "server.log").open("w")
    command = [sys.executable, "-m", "pipelines.cli", "explore", "--model", str(model), "--port", "0",
               "--log-requests", *SMALL_SET]  # fmt: skip
    process = subprocess.Popen(command, stderr=log, stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    address = None
    while address is None and time.monotonic() < deadline:
        if found := re.search(r"(http://127\.0\.0\.1:(\d+)/\?token=[\w-]+)", (tmp_path / "server.log").read_text()):
            address = found.group(1)
        time.sleep(0.05)
    assert address, (tmp_path / "server.log").read_text()
    yield address, tmp_path / "server.log"
    process.terminate()
    process.wait(10)
    log.close()


@pytest.mark.integration
def test_the_page_in_a_browser(server, model, tmp_path, capsys, report):
    chromium = find_chromium()
    if chromium is None:
        pytest.skip("no chromium on this machine (Debian: apt install chromium; .ci/run installs it)")
    address, server_log = server
    port = int(re.search(r":(\d+)/", address).group(1))
    assert _listening_addresses(port) == {"0100007F"}  # 127.0.0.1 and nothing else
    browser = Browser(chromium, tmp_path / "profile")
    try:
        browser.call("Page.enable")
        browser.call("Page.navigate", url=address)
        browser.wait_for("document.body && document.body.dataset.ready === 'yes'")
        first = browser.evaluate("document.getElementById('mean-fmep_total').textContent")
        assert first == _query_text(model, _defaults(), capsys)

        # Drag the expander load's slider from its thumb to 80 % of its track.
        box = browser.evaluate("(() => { const s = document.getElementById('slider-ring.expander_load'); "
                               "const r = s.getBoundingClientRect(); return [r.left, r.top, r.width, r.height, "
                               "(s.value - s.min) / (s.max - s.min)]; })()")  # fmt: skip
        left, top, width, height, share = box
        y = top + height / 2
        browser.mouse("mousePressed", left + share * width, y)
        browser.mouse("mouseMoved", left + 0.8 * width, y)
        browser.mouse("mouseReleased", left + 0.8 * width, y)
        design = browser.evaluate("window.currentDesign()")
        assert design["ring.expander_load"] > _defaults()["ring.expander_load"]
        expected = _query_text(model, design, capsys)
        assert expected != first
        shown = browser.wait_for(f"document.getElementById('mean-fmep_total').textContent === {json.dumps(expected)} "
                                 "&& document.getElementById('mean-fmep_total').textContent")  # fmt: skip
        assert shown == expected

        # Verify: the solver's FMEP on the page is simulate_cycle's for that design.
        button = browser.evaluate("(() => { const r = document.getElementById('verify').getBoundingClientRect(); "
                                  "return [r.left + r.width / 2, r.top + r.height / 2]; })()")  # fmt: skip
        browser.mouse("mousePressed", *button)
        browser.mouse("mouseReleased", *button)
        solver_text = browser.wait_for("document.getElementById('solver-fmep_total').textContent", timeout=300)
        from hifi_solver import simulate_cycle

        result = simulate_cycle(small_case(**design))
        assert solver_text == shown_text("fmep_total", result.scalars["fmep_total"])
        assert browser.evaluate("state.solver.scalars.fmep_total.value") == result.scalars["fmep_total"]
        assert browser.evaluate("document.getElementById('status').textContent").startswith("solver: converged")
        assert browser.evaluate("document.getElementById('sensitivities').hidden")

        # With its sensitivities: the table of the solver's derivatives, one row per variable.
        browser.evaluate("document.getElementById('with-sensitivities').click()")
        browser.mouse("mousePressed", *button)
        browser.mouse("mouseReleased", *button)
        shown_rows = (
            "!document.getElementById('sensitivities').hidden && "
            "document.querySelectorAll('#sensitivity-table tbody tr').length"
        )
        rows = browser.wait_for(shown_rows, timeout=300)
        assert rows == len(design)
        column = browser.evaluate("state.solver.sensitivities.scalars.indexOf('fmep_total')") + 1
        shown_change = browser.evaluate(f"document.getElementById('sensitivity-ring.expander_load').cells[{column}]"
                                        ".textContent")  # fmt: skip
        assert shown_change == browser.evaluate(
            "state.solver.sensitivities.rows.find(r => r.path === 'ring.expander_load').changes.fmep_total.text"
        )
        browser.screenshot(tmp_path / "explorer.png")
    finally:
        browser.close()
    assert (tmp_path / "explorer.png").stat().st_size > 10_000
    text = server_log.read_text()
    computed_ms = [float(m) for m in re.findall(r"POST /api/predict: computed in ([\d.]+) ms", text)]
    answered_ms = [float(m) for m in re.findall(r"POST /api/predict: 200 in ([\d.]+) ms", text)]
    assert computed_ms, text
    assert len(answered_ms) == len(computed_ms), text
    report("explorer: slowest prediction computed, server time", max(computed_ms), "ms")
    report("explorer: the page's first prediction answered, whole request", answered_ms[0], "ms")
    report("explorer: slowest slider move answered, whole request", max(answered_ms[1:]), "ms")
    # Every prediction is computed within the limit, and every slider move (the predictions
    # after the page's first) is answered within it, body reading and all. The page's first
    # prediction is made while Chromium itself is still starting on the same 2 cores (73 to
    # 118 ms seen for the whole request, against 8 to 14 ms for the moves): only its computation
    # is held to the limit.
    assert max(computed_ms) < SLIDER_MS
    assert len(answered_ms) >= 2, text  # the page's prediction and at least one slider move
    assert max(answered_ms[1:]) < SLIDER_MS


# -- the records the Pareto chart draws --------------------------------------------------------

INJECTED = '<img src=x onerror="window.pwned = (window.pwned || 0) + 1">'


def _design(verified: dict[str, Any]) -> dict[str, Any]:
    """A round design as the loop writes it (pipelines.optimization.record.LoopDesign), whose
    verdict holds ``verified``'s entries (the objectives and feasibility) over a converged solve's."""
    verdict = Verdict({}, bool(verified.get("feasible")), ok=True, violation=0.0 if verified.get("feasible") else 1.0)
    design = LoopDesign((0.5,), Solve(True, ("row-1",), {}), verdict, Proposal((0.5,), {"ring.expander_load": 40.0}))
    entry = design.to_json()
    entry["verified"] |= verified
    return entry


def _record(objectives: list[Any], verified: list[dict[str, Any]]) -> dict[str, Any]:
    return {"settings": {"objectives": objectives}, "rounds": [{"designs": [_design(v) for v in verified]}]}


FEASIBLE = {"feasible": True, "fmep_total": 1.0, "oil_left_downstroke": 2.0}
BOTH = [{"name": "fmep_total", "direction": "minimize"}, {"name": "oil_left_downstroke", "direction": "minimize"}]


@pytest.mark.parametrize(
    ("record", "message"),
    [
        ([], "holds an array, not an optimisation record"),
        (42, "holds a number"),
        (None, "holds null"),
        ({"rounds": []}, "no settings.objectives list"),
        ({"settings": {"objectives": BOTH}}, "no rounds list"),
        (_record([{"name": INJECTED, "direction": "minimize"}, BOTH[1]], [FEASIBLE]), "objective '<img src=x"),
        (_record([{"name": ["fmep_total"]}], [FEASIBLE]), "expected an output's name"),
        (_record(BOTH, [{"feasible": True, "fmep_total": 1.0}]), "round 0 design 0 is feasible but lacks a finite "
                                                                 "oil_left_downstroke"),
        (_record(BOTH, [{"feasible": True, "fmep_total": "one", "oil_left_downstroke": 2.0}]), "round 0, design 0 "
                                                                                              "is not allowed"),
        (_record(BOTH, [{"feasible": True, "fmep_total": math.inf, "oil_left_downstroke": 2.0}]), "lacks a finite "
                                                                                                 "fmep_total"),
        ({"settings": {"objectives": BOTH}, "rounds": [{"designs": [{}]}]}, "round 0, design 0 is not allowed"),
        ({"settings": {"objectives": BOTH}, "rounds": [{"designs": 5}]}, "round 0 is not allowed: its designs are int"),
    ],
    ids=["a list", "a number", "null", "no objectives", "no rounds", "an injected objective name",
         "an objective that is no name", "a feasible design lacking an objective", "an objective value as text",
         "an infinite objective value", "a design without its outputs", "designs that are no list"],
)  # fmt: skip
def test_a_record_the_chart_cannot_draw_is_refused_in_one_line(model, record, message):
    with pytest.raises(ValueError, match=r"^loop\.json") as refused:
        check_record(record)
    assert message in str(refused.value)
    assert "\n" not in str(refused.value)
    if record is not None:  # (None is no record to the Explorer)
        answer = pareto_payload(_explorer(model, record))  # an Explorer made without the command's check
        assert answer == {"available": False, "reason": str(refused.value)}


def test_a_good_record_passes_its_check():
    assert [o.name for o in check_record(_record(BOTH, [FEASIBLE, {"feasible": False}]))] == [
        "fmep_total",
        "oil_left_downstroke",
    ]


def test_objectives_in_the_command_line_s_form_pass_their_check():
    """A record may name its objectives as --objectives does (``max:NAME``): the check reads them so."""
    feasible = {"feasible": True, "fmep_total": 1.0, "moft_min_upper": 2.0}
    objectives = check_record(_record(["fmep_total", "max:moft_min_upper"], [feasible]))
    assert [(o.name, o.sign) for o in objectives] == [("fmep_total", 1.0), ("moft_min_upper", -1.0)]
    with pytest.raises(ValueError, match="expected NAME, min:NAME or max:NAME"):
        check_record(_record(["up:fmep_total"], [feasible]))


def test_the_record_in_the_working_folder_is_read_only_when_asked_for(model, tmp_path, monkeypatch):
    served = []
    monkeypatch.setattr(pipelines.explorer, "serve", lambda explorer, port, **options: served.append(explorer))
    record = _record(BOTH, [FEASIBLE])
    (tmp_path / "results" / "optimize").mkdir(parents=True)
    (tmp_path / "results" / "optimize" / "loop.json").write_text(json.dumps(record))
    monkeypatch.chdir(tmp_path)
    assert main(["explore", "--model", str(model), "--port", "0"]) == 0
    assert served[-1].record is None
    assert main(["explore", "--model", str(model), "--port", "0", "--optimization", "results/optimize"]) == 0
    assert served[-1].record == record


# -- the server, in process, with a stand-in solver --------------------------------------------


@dataclass
class Solver:
    """A stand-in for simulate_cycle: the synthetic answer, each call counted, at most how many ran
    at once; ``gate`` (when set) holds every solve until it is opened, ``error`` is raised instead."""

    calls: int = 0
    running: int = 0
    most: int = 0
    gate: threading.Event | None = None
    error: BaseException | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, case: Any) -> Any:
        with self.lock:
            self.calls += 1
            self.running += 1
            self.most = max(self.most, self.running)
        try:
            held = np.ones(1 << 22)  # the 32 MiB a solve holds: twenty at once would hold 640 MiB
            if self.gate is not None:
                assert self.gate.wait(30), "the test never opened the gate"
            if self.error is not None:
                raise self.error
            return synthetic_simulate(case) if held.size else None
        finally:
            with self.lock:
                self.running -= 1


@dataclass
class Live:
    """A running explorer server: its address, token, log lines and stand-in solver."""

    served: Served
    log: list[str]
    solver: Solver

    @property
    def port(self) -> int:
        return self.served.socket.getsockname()[1]

    def request(self, method: str, path: str, body: Any = None, headers: dict[str, str | None] | None = None
                ) -> tuple[int, dict[str, str], str]:  # fmt: skip
        """(status, headers, text) of one request as the page sends it (its Host, token and JSON),
        with ``headers`` changed (None: left out); ``body`` JSON-encoded unless it is text."""
        sent = {TOKEN_HEADER: self.served.token, "Content-Type": "application/json"} | (headers or {})
        data = body if isinstance(body, str | None) else json.dumps(body)
        connection = http.client.HTTPConnection("127.0.0.1", self.port, timeout=30)
        try:
            connection.request(method, path, body=data, headers={k: v for k, v in sent.items() if v is not None})
            response = connection.getresponse()
            return response.status, {k.lower(): v for k, v in response.getheaders()}, response.read().decode()
        finally:
            connection.close()


@pytest.fixture
def live(model, monkeypatch) -> Iterator[Callable[..., Live]]:
    """Start explorer servers in this process (as `serve` would, in a thread) with a stand-in solver."""
    import hifi_solver

    solver = Solver()
    monkeypatch.setattr(hifi_solver, "simulate_cycle", solver)
    started: list[tuple[Served, threading.Thread]] = []

    def start(record: Any = None, *, name: str | None = None, request_timeout: float = 10.0) -> Live:
        lines: list[str] = []
        explorer = Explorer(Surrogate.load(model), _explorer(model).base_case, record, name or str(model))
        served = make_server(explorer, log=lines.append, request_timeout=request_timeout)
        thread = threading.Thread(target=served.server.run, kwargs={"sockets": [served.socket]}, daemon=True)
        thread.start()
        deadline = time.monotonic() + 30
        while not served.server.started and time.monotonic() < deadline:
            time.sleep(0.01)
        assert served.server.started
        started.append((served, thread))
        return Live(served, lines, solver)

    yield start
    for served, thread in started:
        served.server.should_exit = True
        thread.join(10)


DESIGN = {"design": _defaults()}


@dataclass(frozen=True)
class Refused:
    """One request the server must refuse: its status and a fragment of its one-line error.
    ``{port}`` and ``{token}`` in the path and headers are the server's."""

    name: str
    method: str
    path: str
    headers: dict[str, str | None]
    body: Any
    status: int
    message: str


CROSS_SITE = {"Origin": "http://evil.example", "Sec-Fetch-Site": "cross-site"}
# fmt: off
REFUSED = (
    # -- another site's page, or a name rebound to 127.0.0.1 (issue 29: each of these ran a solve) --
    Refused("a cross-site no-cors verify", "POST", "/api/verify",
            {**CROSS_SITE, "Content-Type": "text/plain", TOKEN_HEADER: None}, DESIGN, 403,
            "Origin 'http://evil.example' is not allowed"),
    Refused("a cross-site verify that knows the token", "POST", "/api/verify", CROSS_SITE, DESIGN, 403, "Origin"),
    Refused("a rebound name asking for predictions", "POST", "/api/predict",
            {"Host": "evil.rebind.example:{port}"}, DESIGN, 403, "Host 'evil.rebind.example:"),
    Refused("a rebound name asking for a verify", "POST", "/api/verify",
            {"Host": "evil.rebind.example:{port}", "Origin": "http://evil.rebind.example:{port}"}, DESIGN, 403,
            "is not allowed: expected 127.0.0.1:"),
    Refused("a rebound name asking for the page", "GET", "/", {"Host": "evil.rebind.example"}, None, 403, "Host"),
    Refused("the right name on another port", "GET", "/api/space", {"Host": "127.0.0.1:1"}, None, 403,
            "Host '127.0.0.1:1'"),
    Refused("a sandboxed page (Origin null)", "POST", "/api/verify", {"Origin": "null"}, DESIGN, 403,
            "Origin 'null'"),
    Refused("another site by its fetch metadata", "GET", "/api/space", {"Sec-Fetch-Site": "cross-site"}, None,
            403, "Sec-Fetch-Site 'cross-site' is not allowed"),
    # -- the token ----------------------------------------------------------------------------------
    Refused("no token", "GET", "/api/space", {TOKEN_HEADER: None}, None, 403, "missing or wrong token"),
    Refused("a wrong token", "POST", "/api/verify", {TOKEN_HEADER: "guess"}, DESIGN, 403, "missing or wrong token"),
    Refused("the token in the address only", "GET", "/api/pareto?token={token}", {TOKEN_HEADER: None}, None, 403,
            "missing or wrong token"),
    # -- what is posted ---------------------------------------------------------------------------
    Refused("a form post", "POST", "/api/verify", {"Content-Type": "application/x-www-form-urlencoded"},
            "design=1", 415, "expected application/json"),
    Refused("a text/plain post", "POST", "/api/predict", {"Content-Type": "text/plain"}, DESIGN, 415,
            "Content-Type 'text/plain' is not allowed"),
    Refused("a body nested too deeply", "POST", "/api/verify", {}, "[" * 50_000, 400, "nested too deeply"),
    Refused("a body that is not JSON", "POST", "/api/predict", {}, "{design", 400, "not JSON"),
    Refused("a body that is a list", "POST", "/api/verify", {}, [], 400, 'expected a JSON object {"design"'),
    Refused("a body over 64 KiB", "POST", "/api/predict", {}, " " * 70_000 + "{}", 413, "over 65536 bytes"),
    Refused("a design value as text", "POST", "/api/verify", {},
            {"design": _defaults() | {"ring.expander_load": "700"}}, 400, "'700' is not allowed: expected a number"),
    Refused("a design value that is NaN", "POST", "/api/predict", {},
            json.dumps({"design": _defaults() | {"ring.expander_load": float("nan")}}), 400,  # NaN: Python's JSON
            "expected a finite number"),
    Refused("a design missing a variable", "POST", "/api/verify", {}, {"design": {"ring.expander_load": 700.0}},
            400, "missing design variable"),
    Refused("a design outside its case range", "POST", "/api/verify", {},
            {"design": _defaults() | {"ring.expander_load": -1.0}}, 400, "ring.expander_load"),
)
# fmt: on


@pytest.mark.parametrize("case", REFUSED, ids=[c.name for c in REFUSED])
def test_a_request_only_another_site_or_tool_would_send_is_refused_in_one_line(live, case):
    server = live()
    fill = {"port": server.port, "token": server.served.token}
    headers = {name: None if value is None else value.format(**fill) for name, value in case.headers.items()}
    status, answer_headers, text = server.request(case.method, case.path.format(**fill), case.body, headers)
    assert status == case.status, text[:300]
    error = json.loads(text)["error"]
    assert case.message in error, error
    assert "\n" not in error
    assert "Traceback" not in error
    assert answer_headers["x-frame-options"] == "DENY"
    assert "server" not in answer_headers
    assert server.solver.calls == 0  # refused before any work


def test_the_page_is_served_with_a_policy_that_forbids_inline_script(live):
    server = live()
    for path, kind in (("/", "text/html"), ("/page.js", "text/javascript"), ("/page.css", "text/css")):
        status, headers, _ = server.request("GET", path, headers={TOKEN_HEADER: None})
        assert status == 200
        assert headers["content-type"].startswith(kind)
        policy = dict(part.strip().split(" ", 1) for part in headers["content-security-policy"].split(";"))
        assert policy["script-src"] == "'self'"  # neither 'unsafe-inline' nor 'unsafe-eval'
        assert policy["style-src"] == "'self'"
        assert policy["frame-ancestors"] == "'none'"
        assert headers["x-frame-options"] == "DENY"
        assert "server" not in headers  # no server name, no Python version
    page = (Path(pipelines.explorer.__file__).parent / "page.html").read_text()
    assert not re.search(r"<script(?![^>]*\bsrc=)", page)  # no inline script: the policy would block it
    assert "<style" not in page
    assert not re.search(r"\son[a-z]+=", page)  # no inline event handlers
    script = (Path(pipelines.explorer.__file__).parent / "page.js").read_text()
    for parser in ("innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval("):
        assert parser not in script


def test_the_page_and_the_api_answer_the_page(live):
    server = live()
    status, _, text = server.request("GET", "/api/space")
    assert status == 200
    assert json.loads(text)["scalars"]
    for host in (f"127.0.0.1:{server.port}", f"localhost:{server.port}"):
        page = {"Host": host, "Origin": f"http://{host}", "Sec-Fetch-Site": "same-origin"}
        status, _, text = server.request("POST", "/api/verify", DESIGN, page)
        assert status == 200, text
    assert server.solver.calls == 2


@pytest.mark.parametrize(
    ("error", "status", "message"),
    [
        (ZeroDivisionError("float division by zero"), 500, "the solver failed on this design (ZeroDivisionError)"),
        (MemoryError(), 500, "the solver failed on this design (MemoryError)"),
        (RecursionError("maximum recursion depth exceeded"), 500, "the solver failed on this design (RecursionError)"),
        (ValueError("the section is too large for this machine"), 400, "the section is too large for this machine"),
    ],
    ids=["a solver error", "out of memory", "a recursion error", "a refusal of the case"],
)
def test_a_failing_solve_is_answered_in_one_line_and_frees_the_solver(live, error, status, message):
    server = live()
    server.solver.error = error
    code, _, text = server.request("POST", "/api/verify", DESIGN)
    assert code == status
    answer = json.loads(text)["error"]
    assert answer.startswith(message)
    assert "\n" not in answer
    assert "Traceback" not in answer
    server.solver.error = None
    assert server.request("POST", "/api/verify", DESIGN)[0] == 200  # the next verify is not "busy"


def _in_thread(function: Callable[[], Any]) -> tuple[threading.Thread, list[Any]]:
    out: list[Any] = []
    thread = threading.Thread(target=lambda: out.append(function()), daemon=True)
    thread.start()
    return thread, out


def _wait(condition: Callable[[], bool], timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_twenty_verifies_at_once_are_answered_one_solve_at_a_time(live, report):
    server = live()
    server.solver.gate = threading.Event()
    first, first_answer = _in_thread(lambda: server.request("POST", "/api/verify", DESIGN))
    _wait(lambda: server.solver.running == 1)
    with ThreadPoolExecutor(19) as pool:  # while the first one solves
        others = list(pool.map(lambda _: server.request("POST", "/api/verify", DESIGN), range(19)))
    server.solver.gate.set()
    first.join(30)
    answers = [*first_answer, *others]
    assert len(answers) == 20
    assert answers[0][0] == 200
    assert [status for status, _, _ in others] == [429] * 19
    assert all(json.loads(text)["error"].startswith("busy:") for _, _, text in others)
    assert server.solver.most == 1  # one solve's memory at a time, not twenty
    report("explorer: solves at once for 20 concurrent verifies", server.solver.most)
    assert server.request("POST", "/api/verify", DESIGN)[0] == 200


def test_a_client_that_goes_away_leaves_the_server_answering(live):
    server = live()
    server.solver.gate = threading.Event()
    body = json.dumps(DESIGN).encode()
    head = (f"POST /api/verify HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n{TOKEN_HEADER}: {server.served.token}\r\n"
            f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n").encode()  # fmt: skip
    with socket.create_connection(("127.0.0.1", server.port)) as gone:  # asks for a verify, then leaves
        gone.sendall(head + body)
        _wait(lambda: server.solver.running == 1)
    with socket.create_connection(("127.0.0.1", server.port)) as halfway:  # leaves in the middle of its body
        halfway.sendall(head + body[:10])
    server.solver.gate.set()
    _wait(lambda: server.solver.running == 0)
    assert server.request("POST", "/api/predict", DESIGN)[0] == 200
    _wait(lambda: server.request("POST", "/api/verify", DESIGN)[0] == 200)  # free again once the first solve ends
    assert not any("server:" in line for line in server.log), server.log  # no error of uvicorn's


def test_half_open_connections_are_closed_and_a_slow_body_is_answered(live, monkeypatch, report):
    monkeypatch.setattr(pipelines.explorer, "REQUEST_TIMEOUT", 0.5)
    server = live(request_timeout=0.5)
    silent = [socket.create_connection(("127.0.0.1", server.port)) for _ in range(20)]
    partial = [socket.create_connection(("127.0.0.1", server.port)) for _ in range(20)]
    for connection in partial:  # headers begun, never ended
        connection.sendall(f"GET /api/space HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n".encode())
    assert server.request("GET", "/api/space")[0] == 200  # answered meanwhile
    started = time.monotonic()
    for connection in silent + partial:
        connection.settimeout(10)
        assert connection.recv(1) == b""  # closed by the server
        connection.close()
    report("explorer: 40 half-open connections closed after", time.monotonic() - started, "s")
    assert time.monotonic() - started < 5
    with socket.create_connection(("127.0.0.1", server.port)) as slow:  # a body that stops halfway
        slow.sendall((f"POST /api/predict HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n{TOKEN_HEADER}: "
                      f"{server.served.token}\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{{"
                      ).encode())  # fmt: skip
        slow.settimeout(10)
        received = b""
        while chunk := slow.recv(4096):  # headers and body may come in separate segments; then it closes
            received += chunk
        answer = received.decode()
    assert answer.startswith("HTTP/1.1 408")
    assert "did not arrive within 0.5 s" in answer


# -- other sites' pages, in a browser ----------------------------------------------------------

REBOUND = "rebind.test"  # a name the browser resolves to 127.0.0.1, as a rebinding attacker's DNS would


@pytest.fixture
def browser(tmp_path) -> Iterator[Browser]:
    chromium = find_chromium()
    if chromium is None:
        pytest.skip("no chromium on this machine (Debian: apt install chromium; .ci/run installs it)")
    browser = Browser(chromium, tmp_path / "profile", arguments=[f"--host-resolver-rules=MAP {REBOUND} 127.0.0.1"])
    browser.call("Page.enable")
    try:
        yield browser
    finally:
        browser.close()


FOREIGN_PAGE = """<!doctype html><html><body><script>
window.results = {};
const target = "http://127.0.0.1:PORT", body = JSON.stringify(DESIGN);
async function attempt(name, run) {
  try { const r = await run(); window.results[name] = "answered " + r.status + " " + r.type; }
  catch (error) { window.results[name] = "failed: " + error.name; }
}
(async () => {
  await attempt("no-cors", () => fetch(target + "/api/verify", {method: "POST", mode: "no-cors",
                                       headers: {"Content-Type": "text/plain"}, body}));
  await attempt("cors with the token", () => fetch(target + "/api/verify", {method: "POST", body,
                headers: {"Content-Type": "application/json", "X-Tlocr-Token": "TOKEN"}}));
  await attempt("read the space", () => fetch(target + "/api/space", {headers: {"X-Tlocr-Token": "TOKEN"}}));
  window.done = true;
})();
</script></body></html>"""


def _foreign_site(page: str) -> tuple[http.server.ThreadingHTTPServer, str]:
    """``page`` served on another loopback address (127.0.0.2): another site, to the browser."""

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            body = page.encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, format: str, *args: Any) -> None:
            pass

    site = http.server.ThreadingHTTPServer(("127.0.0.2", 0), Handler)
    threading.Thread(target=site.serve_forever, daemon=True).start()
    return site, f"http://127.0.0.2:{site.server_address[1]}/"


@pytest.mark.integration
def test_another_sites_page_cannot_run_a_verify_in_a_browser(live, browser):
    server = live()
    # The worst case: the other site knows the token (it cannot: it is only in the page's address).
    page = (FOREIGN_PAGE.replace("PORT", str(server.port)).replace("TOKEN", server.served.token)
            .replace("DESIGN", json.dumps(DESIGN)))  # fmt: skip
    site, address = _foreign_site(page)
    try:
        browser.call("Page.navigate", url=address)
        browser.wait_for("window.done === true", timeout=30)
        results = browser.evaluate("window.results")
    finally:
        site.shutdown()
        site.server_close()
    # A simple request the browser sends without asking: the server refuses it (and its
    # Cross-Origin-Resource-Policy keeps even the opaque answer from the page).
    assert any(line.startswith("POST /api/verify: 403") for line in server.log), server.log
    assert results["no-cors"] == "failed: TypeError"
    assert results["cors with the token"] == "failed: TypeError"  # its preflight refused
    assert results["read the space"] == "failed: TypeError"
    assert any(line.startswith("OPTIONS /api/verify: 403") for line in server.log), server.log

    # DNS rebinding: another site's name, resolved to 127.0.0.1, asks for the page and the API.
    browser.call("Page.navigate", url=f"http://{REBOUND}:{server.port}/?token={server.served.token}")
    browser.wait_for("document.readyState === 'complete'")
    assert "is not allowed" in browser.evaluate("document.body.textContent")
    status = browser.evaluate(f"fetch('/api/verify', {{method: 'POST', body: JSON.stringify({json.dumps(DESIGN)}), "
                              f"headers: {{'Content-Type': 'application/json', '{TOKEN_HEADER}': "
                              f"'{server.served.token}'}}}}).then(r => r.status)")  # fmt: skip
    assert status == 403
    assert server.solver.calls == 0

    # The same browser on the page's own address: the verify runs (so the refusals above were the server's).
    browser.call("Page.navigate", url=server.served.address)
    browser.wait_for("document.body && document.body.dataset.ready === 'yes'")
    browser.evaluate("verify()")
    assert server.solver.calls == 1
    assert browser.evaluate("document.getElementById('status').textContent").startswith("solver: converged")


@pytest.mark.integration
def test_names_from_the_server_are_drawn_as_text(live, browser):
    record = _record([{"name": INJECTED, "direction": "minimize"}, BOTH[1]], [FEASIBLE])
    server = live(record, name=INJECTED)  # a model named like markup, and an injected objective
    browser.call("Page.navigate", url=server.served.address)
    browser.wait_for("document.body && document.body.dataset.ready === 'yes'")
    assert browser.evaluate("document.getElementById('model').textContent") == INJECTED
    chart = browser.evaluate("document.getElementById('chart-pareto').textContent")
    assert chart.startswith("Pareto front: loop.json objective '<img src=x onerror=")  # refused, and said as text
    # The page itself, given such names (as a server without the check would send them): text still.
    browser.evaluate(f"state.pareto = {{available: true, x: {json.dumps(INJECTED)}, y: {json.dumps(INJECTED)}, "
                     "points: [{x: 1, y: 2, front: true}, {x: 2, y: 1, front: false}]}; drawPareto()")  # fmt: skip
    assert INJECTED in browser.evaluate("document.getElementById('chart-pareto').textContent")
    time.sleep(0.2)  # time for an image's error handler to fire, were there an image
    assert browser.evaluate("document.querySelectorAll('img').length") == 0
    assert browser.evaluate("window.pwned === undefined")


# -- Ctrl-C --------------------------------------------------------------------------------------


@pytest.mark.integration
def test_ctrl_c_during_a_verify_exits_130_in_one_line(model, tmp_path):
    marker = tmp_path / "solving"
    script = (
        "import signal, sys, time, pathlib\n"
        "signal.signal(signal.SIGINT, signal.default_int_handler)  # whatever the test runner's shell ignores\n"
        "import hifi_solver\n"
        "def solve(case):\n"
        f"    pathlib.Path({str(marker)!r}).write_text('solving')\n"
        "    time.sleep(120)\n"
        "hifi_solver.simulate_cycle = solve\n"
        "from pipelines.cli import main\n"
        f"sys.exit(main(['explore', '--model', {str(model)!r}, '--port', '0']))\n"
    )
    errors = tmp_path / "stderr.txt"
    with errors.open("w") as stream:
        process = subprocess.Popen([sys.executable, "-c", script], stderr=stream, stdout=subprocess.DEVNULL)
    try:
        _wait(lambda: "token=" in errors.read_text(), timeout=120)
        address = re.search(r"(http://127\.0\.0\.1:(\d+)/\?token=([\w-]+))", errors.read_text())
        port, token = int(address.group(2)), address.group(3)

        def ask() -> None:
            connection = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
            try:
                connection.request("POST", "/api/verify", json.dumps(DESIGN),
                                   {TOKEN_HEADER: token, "Content-Type": "application/json"})  # fmt: skip
                connection.getresponse().read()
            except (OSError, http.client.HTTPException):
                pass  # the server went away, as it should
            finally:
                connection.close()

        _in_thread(ask)
        _wait(marker.exists)
        interrupted = time.monotonic()
        process.send_signal(signal.SIGINT)
        code = process.wait(30)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    lines = errors.read_text().strip().splitlines()
    assert code == 130, lines
    assert len(lines) == 2, lines  # the address, then the interrupt
    assert lines[0].startswith("tlocr explore: http://127.0.0.1:")
    assert lines[1] == "tlocr: interrupted"
    assert time.monotonic() - interrupted < 10  # not the 120 s the solve would take
