"""MLflow as the `tlocr` commands set it up (issue 29): it reports nothing unless the user turns its
telemetry on, a tracking server that does not answer fails a command in seconds, in one line, and
a Ctrl-C that its store's cleanup trips over is still one line, "interrupted"."""

from __future__ import annotations

import http.server
import os
import subprocess
import sys
import threading
import time

import pytest

from pipelines.cli import main
from pipelines.tracking import MLFLOW_DEFAULTS


def test_the_defaults_are_set_where_the_user_has_not_set_them(monkeypatch, capsys):
    for name in MLFLOW_DEFAULTS:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "5")  # the user's own choice
    assert main(["case", "show"]) == 0
    assert os.environ["MLFLOW_DISABLE_TELEMETRY"] == "true"
    assert os.environ["MLFLOW_HTTP_REQUEST_MAX_RETRIES"] == "5"
    assert os.environ["MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR"] == MLFLOW_DEFAULTS["MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR"]
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "false")  # telemetry turned on by the user: kept
    assert main(["case", "show"]) == 0
    assert os.environ["MLFLOW_DISABLE_TELEMETRY"] == "false"


# MLflow takes any of these to mean a test or CI run, and then reports nothing whatever we set.
_CI_VARIABLES = ("PYTEST_CURRENT_TEST", "GITHUB_ACTIONS", "CI", "CIRCLECI", "GITLAB_CI", "JENKINS_URL", "TRAVIS",
                 "TF_BUILD", "BITBUCKET_BUILD_NUMBER", "CODEBUILD_BUILD_ARN", "BUILDKITE", "TEAMCITY_VERSION",
                 "CLOUD_RUN_EXECUTION", "RUNBOT_HOST_URL", "RUNBOT_BUILD_NAME", "RUNBOT_WORKER_ID")  # fmt: skip


def test_mlflow_reports_nothing_after_a_command(tmp_path):
    """In a process as a user's (no CI or test variables, a home of its own): after a command,
    MLflow has no telemetry client and has written no installation id."""
    env = {k: v for k, v in os.environ.items() if k not in _CI_VARIABLES and k not in MLFLOW_DEFAULTS}
    env["HOME"] = str(tmp_path)
    env.pop("XDG_CONFIG_HOME", None)
    code = ("import contextlib, io\n"
            "from pipelines.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    assert main(['case', 'show']) == 0\n"
            "import mlflow\n"
            "from mlflow.telemetry.client import get_telemetry_client\n"
            "print(get_telemetry_client() is None)\n")  # fmt: skip
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "True"
    assert not (tmp_path / ".config" / "mlflow").exists()


class _Unavailable(http.server.BaseHTTPRequestHandler):
    """A tracking server that answers every request 503 (down for maintenance, say)."""

    def _answer(self) -> None:
        self.send_response(503)
        self.send_header("Content-Length", "0")
        self.end_headers()

    do_GET = do_POST = _answer

    def log_message(self, format: str, *args: object) -> None:
        pass


@pytest.mark.integration
def test_a_tracking_server_that_fails_every_request_fails_a_query_in_seconds(capsys, monkeypatch, report):
    for name in MLFLOW_DEFAULTS:  # the command's defaults, not whatever this shell has
        monkeypatch.delenv(name, raising=False)
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Unavailable)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    uri = f"http://127.0.0.1:{server.server_address[1]}"
    started = time.monotonic()
    try:
        code = main(["query", "ring.expander_load=700", "--tracking-uri", uri])
    finally:
        server.shutdown()
        server.server_close()
    seconds = time.monotonic() - started
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert len(lines) == 1, lines
    assert f"cannot load the model models:/tlocr-surrogate@champion from {uri}" in lines[0]
    assert "503" in lines[0]
    report("query against a tracking server answering 503: failed after", seconds, "s")
    assert seconds < 30  # MLflow's own defaults retry for about 4 minutes


def test_an_error_of_the_store_after_a_ctrl_c_is_reported_as_the_interrupt(monkeypatch, capsys):
    """What MLflow's SQLAlchemy store does when a Ctrl-C cuts a query short: its pool logs the
    error with a traceback, and the cleanup raises an error of its own chained to the interrupt.
    The command says "interrupted", in one line, and exits 130."""
    import logging

    import pipelines.cli

    def interrupted_in_the_store(path):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            try:
                raise OSError("the connection was cut short")  # the pool's reset of the cut connection
            except OSError:
                logging.getLogger("sqlalchemy.pool.impl.QueuePool").error("Exception during reset", exc_info=True)
            raise RuntimeError("This Session's transaction has been rolled back") from None

    monkeypatch.setattr(pipelines.cli, "load_config", interrupted_in_the_store)
    root = logging.getLogger()
    handler = logging.StreamHandler(sys.stderr)  # the handler basicConfig would add, in this test's stderr
    monkeypatch.setattr(root, "handlers", [handler])
    assert main(["case", "show"]) == 130
    assert capsys.readouterr().err.strip().splitlines() == ["tlocr: interrupted"]
