"""No process outlives its command: after kill -9 of `tlocr generate` or `tlocr optimize` (the
command's own process, not its process group), none of its workers, nor the resource tracker,
is alive within 5 s (dataset.runner.end_with_parent).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipelines.cli import main
from tests.support import SMALL_SET

# The bound; the workers look for their parent every 0.5 s (PARENT_POLL_SECONDS).
ENDED_WITHIN_SECONDS = 5.0


def _processes() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, state letter) of every process, from /proc."""
    table = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:  # it ended while we looked
                continue
            fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (name) "
            table[int(entry.name)] = (int(fields[1]), fields[0])
    return table


def _descendants(pid: int) -> set[int]:
    table = _processes()
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, (parent, _) in table.items() if parent in frontier} - found
        found |= frontier
    return found


def _alive(pids: set[int]) -> set[int]:
    """Those of ``pids`` still running (a zombie has ended; whoever adopted it may reap it late)."""
    table = _processes()
    return {pid for pid in pids if pid in table and table[pid][1] != "Z"}


def _kill_parent_while_its_workers_solve(argv: list[str], workers: int) -> tuple[set[int], set[int]]:
    """Start the command, wait until ``workers`` worker processes run under it, kill -9 the command
    alone; returns its descendants then and those still alive ENDED_WITHIN_SECONDS later."""
    command = subprocess.Popen([sys.executable, "-m", "pipelines.cli", *argv], start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    descendants: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while len(descendants) < workers + 1:  # the workers and the resource tracker
            assert command.poll() is None, "the command ended before its workers started"
            assert time.monotonic() < deadline, "the workers did not start"
            time.sleep(0.2)
            descendants = _descendants(command.pid)
        time.sleep(1.0)  # the workers are past their start-up, solving
        descendants = _descendants(command.pid)
        os.kill(command.pid, signal.SIGKILL)
        command.wait()
        ended_by = time.monotonic() + ENDED_WITHIN_SECONDS
        while _alive(descendants) and time.monotonic() < ended_by:
            time.sleep(0.1)
        return descendants, _alive(descendants)
    finally:
        for pid in _alive(descendants):  # a failing test leaves nothing behind either
            os.kill(pid, signal.SIGKILL)


@pytest.mark.integration
@pytest.mark.parametrize("engine", [[], ["--scheduler", "local"]], ids=["processes", "dask-local"])
def test_killing_generate_ends_its_workers(tmp_path, engine):
    argv = ["generate", "--n", "8", "--seed", "3", "--workers", "2", "--no-track", "--out", str(tmp_path / "d"),
            *engine, *SMALL_SET]  # fmt: skip
    descendants, alive = _kill_parent_while_its_workers_solve(argv, workers=2)
    assert len(descendants) >= 3
    assert not alive, f"alive {ENDED_WITHIN_SECONDS:g} s after the kill: {sorted(alive)} of {sorted(descendants)}"


@pytest.mark.integration
def test_killing_optimize_ends_its_workers(tmp_path):
    data = tmp_path / "d"
    assert main(["generate", "--n", "4", "--seed", "3", "--workers", "2", "--no-track", "--out", str(data),
                 *SMALL_SET]) == 0  # fmt: skip
    argv = ["optimize", "--data", str(data), "--budget", "6", "--batch", "2", "--workers", "2",
            "--out", str(tmp_path / "out"), "--tracking-uri", f"sqlite:///{tmp_path / 'mlflow.db'}"]  # fmt: skip
    descendants, alive = _kill_parent_while_its_workers_solve(argv, workers=2)
    assert len(descendants) >= 3
    assert not alive, f"alive {ENDED_WITHIN_SECONDS:g} s after the kill: {sorted(alive)} of {sorted(descendants)}"


def test_a_killed_commands_run_is_marked_killed_by_the_next(tmp_path):
    """A run whose process died with it RUNNING (kill -9 leaves no chance to end it) and its
    RUNNING child are marked KILLED when the next run of the experiment starts on this host; a
    live process's run is left alone."""
    import socket

    import mlflow

    from pipelines.tracking import HOST_TAG, PID_TAG, start_run

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    with start_run("tlocr-surrogate", uri=uri):
        pass  # the experiment, with its artifact location
    client = mlflow.MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name("tlocr-surrogate").experiment_id
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = gone.stdout.strip()
    host = socket.gethostname()
    killed = client.create_run(experiment, tags={HOST_TAG: host, PID_TAG: dead_pid}).info.run_id
    trial = client.create_run(experiment, tags={"mlflow.parentRunId": killed}).info.run_id
    alive = client.create_run(experiment, tags={HOST_TAG: host, PID_TAG: str(os.getpid())}).info.run_id
    with start_run("tlocr-surrogate", uri=uri) as active:
        mine = active.active_run().info.run_id
        assert client.get_run(mine).data.tags[PID_TAG] == str(os.getpid())
    assert [client.get_run(r).info.status for r in (killed, trial, alive, mine)] == [
        "KILLED", "KILLED", "RUNNING", "FINISHED"]  # fmt: skip
