"""`tlocr train` and `tlocr query` end to end on a synthetic store, the champion rule, and serving."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from pipelines.cli import main
from pipelines.workflows.train import champion_decision
from surrogate.building import SurrogateConfig
from surrogate.testing import write_synthetic_store


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A synthetic store, and one `tlocr train` of it (2 HPO trials) into a fresh sqlite tracking store."""
    root = tmp_path_factory.mktemp("surrogate")
    store = root / "store"
    write_synthetic_store(store, 200, seed=4, noise=0.01)
    uri = f"sqlite:///{root / 'mlflow.db'}"
    argv = ["train", "--data", str(store), "--hpo-trials", "2", "--no-baseline", "--device", "cpu",
            "--max-epochs", "120", "--out", str(root / "train"), "--tracking-uri", uri, "--json"]  # fmt: skip
    started = time.perf_counter()
    code = main(argv)
    return {"root": root, "store": store, "uri": uri, "code": code, "seconds": time.perf_counter() - started}


def _design(store: Path) -> dict[str, float]:
    from dataset.design_space import default_design_space

    return {v.path: v.default for v in default_design_space().variables}


def _items(design: dict[str, float]) -> list[str]:
    return [f"{path}={value!r}" for path, value in design.items()]


@pytest.mark.integration
def test_train_registers_a_champion_with_its_lineage(trained, report):
    import mlflow

    assert trained["code"] == 0
    report("tlocr train, 200 synthetic designs, 2 HPO trials, no GP", trained["seconds"], "s")
    out = trained["root"] / "train"
    evaluation = json.loads((out / "evaluation.json").read_text())
    assert evaluation["champion"]["promoted"]
    assert evaluation["champion"]["reason"] == "no champion yet"
    assert evaluation["rows"]["left_out"] == 2
    for name in ("parity.png", "curves.png", "history.png"):
        assert (out / "plots" / name).stat().st_size > 1000
    card = (out / "surrogate" / "model_card.md").read_text()
    assert "Model files are code" in card
    assert "retained variance" in card
    # PCA keeps the configured share of each curve's variance unless the component cap stops it first
    defaults = SurrogateConfig()
    compression = evaluation["curve_compression"]
    assert set(compression) == set(evaluation["curves"])
    for figures in compression.values():
        assert 1 <= figures["components"] <= defaults.max_components
        assert figures["retained_variance"] <= 1 + 1e-12
        assert figures["retained_variance"] >= defaults.pca_variance or figures["components"] == defaults.max_components
        assert figures["reconstruction_rmse"] >= 0
    client = mlflow.MlflowClient(tracking_uri=trained["uri"])
    champion = client.get_model_version_by_alias("tlocr-surrogate", "champion")
    assert str(champion.version) == "1"
    run = client.get_run(evaluation["run_id"])
    assert len(run.data.tags["dataset_digest"]) == 16
    assert run.inputs.dataset_inputs[0].dataset.digest == run.data.tags["dataset_digest"]
    experiment = client.get_experiment_by_name("tlocr-surrogate")
    trials = client.search_runs([experiment.experiment_id], f"tags.mlflow.parentRunId = '{run.info.run_id}'")
    assert len(trials) == 2
    assert all("validation_rmse" in t.data.metrics for t in trials)
    assert run.data.metrics["curve_retained_variance_oil_left"] == compression["oil_left"]["retained_variance"]
    history = client.get_metric_history(run.info.run_id, "scalar_validation_nll")
    assert len(history) > 10  # per-epoch metrics, logged in batches
    assert sorted(m.step for m in history) == list(range(len(history)))


def test_train_refuses_a_split_too_small_before_any_work(tmp_path, capsys):
    store = tmp_path / "store"
    write_synthetic_store(store, 30, seed=1)  # its ids put a single row in the calibration split
    argv = ["train", "--data", str(store), "--hpo-trials", "2", "--out", str(tmp_path / "train"),
            "--tracking-uri", f"sqlite:///{tmp_path / 'mlflow.db'}"]  # fmt: skip
    assert main(argv) == 2
    assert "the calibration split has 1 rows; at least 2 are needed" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]  # no output folder, no tracking store


@pytest.mark.parametrize(("weight", "message"), [
    ("-1", "--gradient-weight = '-1' is not allowed: expected a number >= 0"),
    ("heavy", "--gradient-weight = 'heavy' is not allowed: expected a number >= 0"),
    ("1", "gradient_weight = 1.0 needs a dataset with sensitivities (tlocr generate --sensitivities)"),
])  # fmt: skip
def test_train_refuses_a_gradient_weight_it_cannot_use_before_any_work(tmp_path, capsys, weight, message):
    store = tmp_path / "store"
    write_synthetic_store(store, 80, seed=4)  # no sensitivities
    argv = ["train", "--data", str(store), "--gradient-weight", weight, "--out", str(tmp_path / "train"),
            "--tracking-uri", f"sqlite:///{tmp_path / 'mlflow.db'}"]  # fmt: skip
    assert main(argv) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]  # after the dataset's row count, if read
    assert last.startswith("tlocr: error: ")
    assert message in last
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]


def test_champion_rule():
    old = {"fmep_total": 0.02, "moft_min_upper": 0.03, "moft_min_lower": 0.03, "oil_left_downstroke": 0.04}
    assert champion_decision(old, None) == (True, "no champion yet")
    better = {k: 0.9 * v for k, v in old.items()}
    assert champion_decision(better, old)[0]
    # lower mean, but one output 6 % worse than the champion's: refused
    mixed = dict(better, fmep_total=0.0212)
    wins, reason = champion_decision(mixed, old)
    assert not wins
    assert "fmep_total" in reason
    # 4 % worse on one output and a lower mean: accepted (within the 5 % allowance)
    assert champion_decision(dict(better, fmep_total=0.0208), old)[0]
    assert not champion_decision(old, old)[0]  # a tie is not a win


@pytest.mark.integration
def test_a_second_training_follows_the_champion_rule(trained, capsys):
    capsys.readouterr()
    # The full evaluation: the GP on every scalar, the learning curve and the held-out corner.
    argv = ["train", "--data", str(trained["store"]), "--hpo-trials", "0", "--device", "cpu",
            "--max-epochs", "120", "--out", str(trained["root"] / "train2"), "--tracking-uri", trained["uri"],
            "--full-evaluation", "--json"]  # fmt: skip
    assert main(argv) == 0
    printed = json.loads(capsys.readouterr().out)
    assert set(printed["baseline"]) == set(printed["ensemble"])
    corner = printed["corner"]
    assert corner["path"] == "ring.expander_load"
    assert corner["rows_corner"] > 0
    for name in ("fmep_total", "oil_left_downstroke"):
        assert set(corner[name]) == {f"median_{f}_{side}" for f in ("sigma", "error")
                                     for side in ("inside", "corner", "corner_of_rows")}  # fmt: skip
    assert set(printed["learning_curve"]) == {"100", str(printed["rows"]["usable"])}
    second = printed["champion"]
    assert second["champion_version"] == "1"
    assert (second["promoted"], second["reason"]) == champion_decision(
        second["challenger_nrmse"], second["champion_nrmse"]
    )


@pytest.mark.integration
def test_query_answers_in_the_design_json_format(trained, capsys):
    from surrogate.predictor import Surrogate

    design = _design(trained["store"])
    capsys.readouterr()
    assert main(["query", *_items(design), "--json", "--tracking-uri", trained["uri"]]) == 0
    records = json.loads(capsys.readouterr().out)
    assert len(records) == 1
    assert records[0]["id"] == "0"
    record = records[0]
    assert set(record["fmep_total"]) == {"mean", "std"}
    assert record["fmep_total"]["std"] > 0
    # the champion answers as the saved files of the training that holds the alias
    evaluation = json.loads((trained["root"] / "train" / "evaluation.json").read_text())
    assert evaluation["model_uri"] == "models:/tlocr-surrogate/1"
    second = json.loads((trained["root"] / "train2" / "evaluation.json").read_text())
    champion = "train2" if second["champion"]["promoted"] else "train"
    values = np.array([list(design.values())])
    local = Surrogate.load(trained["root"] / champion / "surrogate").predict(values)
    assert record["fmep_total"]["mean"] == pytest.approx(float(local.mean["fmep_total"][0]), rel=1e-12)
    # and a version named by --model answers as its own files
    assert main(["query", *_items(design), "--json", "--model", "models:/tlocr-surrogate/1",
                 "--tracking-uri", trained["uri"]]) == 0  # fmt: skip
    first = Surrogate.load(trained["root"] / "train" / "surrogate").predict(values)
    answer = json.loads(capsys.readouterr().out)[0]
    assert answer["fmep_total"]["mean"] == pytest.approx(float(first.mean["fmep_total"][0]), rel=1e-12)


@pytest.mark.integration
def test_the_champion_is_queried_without_mlflow_and_a_new_one_seen_at_once(trained, tmp_path):
    """The registry's champion is resolved by sqlite3 and read from the local content-addressed copy:
    no mlflow, pandas, scipy or torch on that path; moving the alias changes the answer at once."""
    import mlflow

    design = _design(trained["store"])
    argv = ["query", *_items(design), "--json", "--tracking-uri", trained["uri"]]
    code = ("import contextlib, io, json, sys\n"
            "from pipelines.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()) as out:\n"
            f"    code = main({argv!r})\n"
            "heavy = sorted(m for m in ('mlflow', 'pandas', 'scipy', 'torch', 'sqlalchemy') if m in sys.modules)\n"
            "print(json.dumps({'code': code, 'heavy': heavy, 'answer': json.loads(out.getvalue())}))\n")  # fmt: skip
    env = {**os.environ, "TLOCR_CACHE_DIR": str(tmp_path / "cache")}

    def query() -> dict:
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
        return json.loads(result.stdout)

    client = mlflow.MlflowClient(tracking_uri=trained["uri"])
    champion = client.get_model_version_by_alias("tlocr-surrogate", "champion")
    versions = client.search_model_versions("name = 'tlocr-surrogate'")
    other = next((v for v in versions if v.version != champion.version), None)
    if other is None:  # this test alone: a second version of the same files
        other = client.create_model_version("tlocr-surrogate", source=champion.source, run_id=champion.run_id)
    first = query()  # copies the champion's weights into the cache
    again = query()  # from the copy
    assert (first["code"], first["heavy"]) == (0, [])
    assert (again["code"], again["heavy"]) == (0, [])
    assert again["answer"] == first["answer"]
    index = json.loads((tmp_path / "cache" / "models" / "index.json").read_text())
    assert [key.split("|")[2] for key in index] == [str(champion.version)]
    try:
        client.set_registered_model_alias("tlocr-surrogate", "champion", other.version)
        moved = query()
        assert moved["heavy"] == []
        # the new champion's own files, as MLflow hands them out
        from surrogate.predictor import Surrogate

        mlflow.set_tracking_uri(trained["uri"])
        files = Path(mlflow.artifacts.download_artifacts(f"models:/tlocr-surrogate/{other.version}"))
        expected = Surrogate.load(files / "artifacts" / "surrogate").predict(np.array([list(design.values())]))
        for name, value in moved["answer"][0].items():
            if name != "id":
                assert value["mean"] == pytest.approx(float(expected.mean[name][0]), rel=1e-12)
        if other.source != champion.source:  # another training's weights: another answer
            assert moved["answer"] != first["answer"]
    finally:
        client.set_registered_model_alias("tlocr-surrogate", "champion", champion.version)
    index = json.loads((tmp_path / "cache" / "models" / "index.json").read_text())
    assert sorted(key.split("|")[2] for key in index) == sorted([str(champion.version), str(other.version)])


@pytest.mark.integration
def test_query_csv_and_domain_warnings(trained, tmp_path, capsys):
    design = _design(trained["store"])
    paths = list(design)
    rows = [dict(design), dict(design, **{"ring.expander_load": 5000.0})]
    csv = tmp_path / "designs.csv"
    csv.write_text(",".join(["id", *paths]) + "\n" + "\n".join(
        ",".join([f"d{k}", *(repr(row[p]) for p in paths)]) for k, row in enumerate(rows)) + "\n")  # fmt: skip
    capsys.readouterr()
    assert main(["query", "--csv", str(csv), "--json", "--tracking-uri", trained["uri"]]) == 0
    captured = capsys.readouterr()
    assert [r["id"] for r in json.loads(captured.out)] == ["d0", "d1"]
    assert "ring.expander_load = 5000 is outside the design space" in captured.err
    assert main(["query", "--csv", str(csv), "--strict", "--tracking-uri", trained["uri"]]) == 2
    assert "--strict" in capsys.readouterr().err

    # A spreadsheet's byte-order mark is not part of the first name; a row with a value too many is refused.
    text = csv.read_text()
    csv.write_text("\ufeff" + text)
    assert main(["query", "--csv", str(csv), "--json", "--tracking-uri", trained["uri"]]) == 0
    assert [r["id"] for r in json.loads(capsys.readouterr().out)] == ["d0", "d1"]
    lines = text.splitlines()
    csv.write_text("\n".join([*lines[:2], lines[2] + ",1.0"]) + "\n")
    assert main(["query", "--csv", str(csv), "--json", "--tracking-uri", trained["uri"]]) == 2
    assert "row 1 has more values than the header has names" in capsys.readouterr().err


@pytest.mark.integration
@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"ring.colour": "1"}, "unknown design variable(s) 'ring.colour'"),
        ({"ring.expander_load": None}, "missing design variable(s) ring.expander_load"),
        ({"ring.expander_load": "heavy"}, "ring.expander_load = 'heavy' is not allowed: expected a number"),
        ({"ring.expander_load": "nan"}, "ring.expander_load = 'nan' is not allowed: expected a finite number"),
        ({"ring.expander_load": "-750"}, "ring.expander_load = '-750' is not allowed: outside the case's range > 0"),
        ({"ring.expander_load": "1e300"}, "design 0: the surrogate's prediction of fmep_total is not finite"),
    ],
)
def test_query_bad_input_is_one_line_and_exit_2(trained, capsys, change, message):
    design = {k: repr(v) for k, v in _design(trained["store"]).items()}
    for key, value in change.items():
        if value is None:
            del design[key]
        else:
            design[key] = value
    capsys.readouterr()
    assert main(["query", *(f"{k}={v}" for k, v in design.items()), "--tracking-uri", trained["uri"]]) == 2
    err = capsys.readouterr().err
    assert message in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.integration
def test_query_without_a_champion_says_so(tmp_path, capsys):
    from pipelines.tracking import start_run

    uri = f"sqlite:///{tmp_path / 'empty.db'}"
    # No store at all: said at once, and the query creates none (opening it would make an empty one).
    assert main(["query", *_items(_design(tmp_path)), "--tracking-uri", uri]) == 2
    assert f"no tracking store at {str(tmp_path / 'empty.db')!r}" in capsys.readouterr().err
    assert not (tmp_path / "empty.db").exists()
    with start_run("tlocr-datasets", uri=uri):  # a store with runs but no model
        pass
    assert main(["query", *_items(_design(tmp_path)), "--tracking-uri", uri]) == 1
    assert f"no champion in {uri}: run tlocr train" in capsys.readouterr().err
    # A store that cannot be opened is not a store without a champion.
    assert main(["query", *_items(_design(tmp_path)), "--tracking-uri", "bogus://x"]) == 2
    error = capsys.readouterr().err
    assert "tracking URI 'bogus://x' is not allowed" in error
    assert "no champion" not in error


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _post(url: str, payload: dict) -> tuple[int, str]:
    request = urllib.request.Request(url, json.dumps(payload).encode(), {"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(request, timeout=30) as response:
            return response.status, response.read().decode()
    except urllib.error.HTTPError as error:
        return error.code, error.read().decode()


def _serve(mlflow_cli: Path, port: int, env: dict, cwd: Path, stderr) -> subprocess.Popen:
    command = [str(mlflow_cli), "models", "serve", "-m", "models:/tlocr-surrogate@champion", "--env-manager", "local",
               "-h", "127.0.0.1", "-p", str(port), "-w", "1"]  # fmt: skip
    return subprocess.Popen(command, env=env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True)


@pytest.mark.integration
def test_mlflow_serves_the_champion(trained, tmp_path):
    port = _free_port()
    mlflow_cli = Path(sys.executable).with_name("mlflow")
    # the server execs uvicorn by name: the environment's scripts must be on PATH
    env = dict(os.environ, MLFLOW_TRACKING_URI=trained["uri"],
               PATH=os.pathsep.join([str(mlflow_cli.parent), os.environ.get("PATH", "")]))  # fmt: skip
    log = tmp_path / "server.log"
    with log.open("wb") as stderr:
        server = _serve(mlflow_cli, port, env, tmp_path, stderr)
    try:
        deadline = time.monotonic() + 90  # loading mlflow, torch and the model: ~10 s here, slower on a busy CI
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/ping", timeout=2) as response:
                    if response.status == 200:
                        break
            except OSError:
                pass
            assert server.poll() is None, log.read_text()[-2000:]
            assert time.monotonic() < deadline, "the model server did not start within 90 s"
            time.sleep(0.5)
        design = _design(trained["store"])
        status, body = _post(f"http://127.0.0.1:{port}/invocations", {"dataframe_records": [design]})
        assert status == 200, body
        answer = json.loads(body)["predictions"][0]
        assert answer["fmep_total_mean"] > 0
        assert answer["fmep_total_std"] > 0
        status, body = _post(f"http://127.0.0.1:{port}/invocations",
                             {"dataframe_records": [dict(design, **{"ring.expander_load": "heavy"})]})  # fmt: skip
        assert 400 <= status < 500, (status, body)
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()
