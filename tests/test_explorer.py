"""`tlocr explore`: its answers are `tlocr query`'s and `simulate_cycle`'s, it listens on loopback only,
and the page works in a real browser (headless Chromium: slider, prediction, verify, screenshot)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _browser import Browser, find_chromium
from test_cycle import SMALL, small_case

from dataset.design_space import default_design_space
from pipelines.cli import main
from pipelines.explorer import Explorer, pareto_payload, predict_payload, verify_payload
from pipelines.workflows.query import shown_text
from surrogate.predictor import Surrogate
from surrogate.testing import synthetic_simulate, write_synthetic_store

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


def test_the_pareto_front_of_an_optimisation_record(model):
    verified = [
        {"feasible": True, "fmep_total": x, "oil_left_downstroke": y} for x, y in ((1, 3), (2, 2), (3, 1), (3, 3))
    ]
    verified.append({"feasible": False, "fmep_total": 0, "oil_left_downstroke": 0})  # infeasible: never on the front
    objectives = [
        {"name": "fmep_total", "direction": "minimize"},
        {"name": "oil_left_downstroke", "direction": "minimize"},
    ]
    record = {"settings": {"objectives": objectives}, "rounds": [{"designs": [{"verified": v} for v in verified]}]}
    front = pareto_payload(_explorer(model, record))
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
        if found := re.search(r"(http://127\.0\.0\.1:(\d+)/)", (tmp_path / "server.log").read_text()):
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
    port = int(address.rsplit(":", 1)[1].strip("/"))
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
        browser.screenshot(tmp_path / "explorer.png")
    finally:
        browser.close()
    assert (tmp_path / "explorer.png").stat().st_size > 10_000
    predict_ms = [float(m) for m in re.findall(r"POST /api/predict: 200 in ([\d.]+) ms", server_log.read_text())]
    assert predict_ms, server_log.read_text()
    report("explorer: slowest prediction answered, server time", max(predict_ms), "ms")
    assert max(predict_ms) < SLIDER_MS
