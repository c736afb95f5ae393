"""MLflow tracking for the `tlocr` commands (docs/model.md 5), shared by generate, train and optimise.

Where runs go: ``--tracking-uri``, then ``MLFLOW_TRACKING_URI``, then ``sqlite:///mlflow.db``
in the working directory (MLflow 3 refuses the old ./mlruns file store). Artifacts go beside a
sqlite database, in ``mlartifacts/<experiment>``, set explicitly when the experiment is
created so that nothing lands wherever the MLflow default points; a tracking server chooses
its own. mlflow is imported inside these functions, never when `tlocr --help` runs.

MLflow's defaults are changed, before it is imported, where the user has not set them
(:func:`mlflow_defaults`): its usage telemetry is off (MLflow 3 otherwise reports usage and
writes an installation id under ~/.config/mlflow), and a tracking server that does not answer
fails a command in seconds rather than after minutes of retries.
"""

from __future__ import annotations

import contextlib
import os
import socket
from collections.abc import Iterator, Mapping, MutableMapping
from pathlib import Path
from typing import Any

__all__ = [
    "DATASETS_EXPERIMENT",
    "MLFLOW_DEFAULTS",
    "artifact_location",
    "check_store",
    "log_dataset",
    "mlflow_defaults",
    "start_run",
    "tracking_uri",
]

DATASETS_EXPERIMENT = "tlocr-datasets"

# A design tool for proprietary engines reports nothing by default: MLFLOW_DISABLE_TELEMETRY=false
# turns MLflow's telemetry back on. MLflow's own HTTP defaults (7 retries with a backoff factor of 2,
# 120 s a request) keep a command waiting for minutes on a server that is down; these give up
# after two retries (about 3 s of waiting) and 30 s a request.
MLFLOW_DEFAULTS = {
    "MLFLOW_DISABLE_TELEMETRY": "true",
    "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "2",
    "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
    "MLFLOW_HTTP_REQUEST_TIMEOUT": "30",
}
# How long a tracking server may take to accept a connection before a command calls it unreachable [s].
CONNECT_TIMEOUT = 5.0


def mlflow_defaults(environ: MutableMapping[str, str] = os.environ) -> None:
    """Set MLFLOW_DEFAULTS in ``environ`` where they are not set; must run before mlflow is imported
    (it starts its telemetry client on import)."""
    for name, value in MLFLOW_DEFAULTS.items():
        environ.setdefault(name, value)


mlflow_defaults()  # at import; the command line imports this module before it runs any command


def tracking_uri(option: str | None = None) -> str:
    """The tracking URI: ``option``, else $MLFLOW_TRACKING_URI, else sqlite:///<cwd>/mlflow.db."""
    if option:
        return option
    if environment := os.environ.get("MLFLOW_TRACKING_URI"):
        return environment
    return f"sqlite:///{Path.cwd() / 'mlflow.db'}"


# The stores MLflow 3 opens; any other scheme it refuses only after seconds of imports.
STORE_SCHEMES = ("sqlite", "http", "https", "postgresql", "mysql", "mssql", "databricks", "databricks-uc", "uc")
_SQLITE_HEADER = b"SQLite format 3\x00"


def check_store(uri: str, *, write: bool) -> None:
    """ValueError, in one line, when the tracking store at ``uri`` cannot be used; touches nothing.

    A sqlite store must be an SQLite file, or (``write``: a command that logs) a file that can
    be created with its artifact folder beside it. Without ``write`` (a query) a missing database
    is an error: opening it would create an empty store. A server (http, https) must accept a
    connection within CONNECT_TIMEOUT; other stores are checked for their scheme only.
    """
    from hifi_solver.files import unwritable_reason

    scheme = uri.partition("://")[0] if "://" in uri else ""
    if scheme not in STORE_SCHEMES:
        raise ValueError(f"tracking URI {uri!r} is not allowed: expected sqlite:///FILE or a server "
                         f"({', '.join(STORE_SCHEMES[1:])})")  # fmt: skip
    if scheme in ("http", "https"):
        _check_reachable(uri)
    if scheme != "sqlite":
        return
    database = Path(uri[len("sqlite:///") :])
    if database.is_dir():
        raise ValueError(f"tracking store {str(database)!r} is a folder, not an SQLite file")
    if database.exists():
        try:
            with database.open("rb") as stream:
                header = stream.read(len(_SQLITE_HEADER))
        except OSError as error:
            raise ValueError(f"tracking store {str(database)!r} cannot be read ({error.strerror})") from None
        if header and header != _SQLITE_HEADER:  # an empty file is an empty database to SQLite
            raise ValueError(f"tracking store {str(database)!r} is not an SQLite database (damaged, or another "
                             "kind of file); move it aside or give --tracking-uri")  # fmt: skip
    elif not write:
        raise ValueError(f"no tracking store at {str(database)!r}: train a model first (tlocr train), or give "
                         "--tracking-uri URI or --model DIR")  # fmt: skip
    if write and database.exists() and not os.access(database, os.W_OK):
        raise ValueError(f"cannot write the tracking store {str(database)!r}: the file is read-only")
    if write and (reason := unwritable_reason(database.parent)):
        raise ValueError(f"cannot write the tracking store {str(database)!r}: {reason}")


def _check_reachable(uri: str) -> None:
    """ValueError when the tracking server at ``uri`` does not accept a connection: said at once,
    where MLflow would retry first."""
    from urllib.parse import urlsplit

    try:
        parts = urlsplit(uri)
        host, port = parts.hostname, parts.port or (443 if parts.scheme == "https" else 80)
    except ValueError:  # a port that is not a number
        raise ValueError(f"tracking URI {uri!r} is not allowed: expected http(s)://HOST[:PORT]") from None
    if not host:
        raise ValueError(f"tracking URI {uri!r} is not allowed: expected http(s)://HOST[:PORT]")
    from urllib.request import getproxies, proxy_bypass

    if getproxies().get(parts.scheme) and not proxy_bypass(host):
        return  # reached through a proxy, as MLflow's requests will be: its bounded retries decide
    try:
        socket.create_connection((host, port), timeout=CONNECT_TIMEOUT).close()
    except OSError as error:
        reason = error.strerror or ("no answer" if isinstance(error, TimeoutError) else type(error).__name__)
        raise ValueError(f"the tracking server {uri} cannot be reached ({reason}): start it, or give another "
                         "--tracking-uri") from None  # fmt: skip


def artifact_location(uri: str, experiment: str) -> str | None:
    """Where an experiment's artifacts go: ``mlartifacts/<experiment>`` beside a sqlite database
    (a file URI), or None (the server's choice) for any other store."""
    prefix = "sqlite:///"
    if not uri.startswith(prefix):
        return None
    database = Path(uri[len(prefix) :])
    database = database if database.is_absolute() else Path.cwd() / database
    return (database.parent / "mlartifacts" / experiment).as_uri()


@contextlib.contextmanager
def start_run(
    experiment: str,
    *,
    uri: str | None = None,
    run_name: str | None = None,
    tags: Mapping[str, str] | None = None,
    run_id: str | None = None,
) -> Iterator[Any]:
    """An active MLflow run in ``experiment`` (created with its artifact location if new); yields mlflow.

    ``run_id`` reopens that run (a resumed job logs into its first run). Started while another
    run is active (a retraining inside an optimisation), it is that run's child. The run ends
    FAILED if the block raises, FINISHED otherwise. Each run is tagged with its host and process,
    so that a run whose process was killed (``kill -9`` leaves it RUNNING) is marked KILLED when
    the next run of the experiment starts on that host (:func:`_end_orphaned_runs`).
    """
    import warnings

    quiet_artifact_progress()
    import mlflow

    uri = tracking_uri(uri)
    with warnings.catch_warnings():
        # MLflow's SQLAlchemy store configures its mappers on import with a loader strategy that
        # SQLAlchemy 2.1 deprecates; not ours to fix, and not the user's concern.
        warnings.filterwarnings(
            "ignore", message="The ``noload`` loader strategy is deprecated", category=DeprecationWarning
        )
        client = mlflow.MlflowClient(tracking_uri=uri)
    found = client.get_experiment_by_name(experiment)
    if found is None:
        experiment_id = client.create_experiment(experiment, artifact_location=artifact_location(uri, experiment))
    else:
        experiment_id = found.experiment_id
        _end_orphaned_runs(client, experiment_id)
    previous = mlflow.get_tracking_uri()
    mlflow.set_tracking_uri(uri)
    owner = {HOST_TAG: socket.gethostname(), PID_TAG: str(os.getpid())}
    try:
        with mlflow.start_run(run_id=run_id, experiment_id=None if run_id else experiment_id,
                              run_name=None if run_id else run_name, tags=dict(tags or {}) | owner,
                              nested=mlflow.active_run() is not None):  # fmt: skip
            yield mlflow
    finally:
        mlflow.set_tracking_uri(previous)


def quiet_artifact_progress() -> None:
    """No MLflow artifact progress bar off a terminal: its carriage returns would fill a log."""
    import sys

    if not sys.stderr.isatty():
        os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")


HOST_TAG, PID_TAG = "tlocr.host", "tlocr.pid"


def _end_orphaned_runs(client: Any, experiment_id: str) -> None:
    """Mark KILLED the RUNNING runs of ``experiment_id`` started on this host by a process that is
    gone, and their RUNNING children (the tuning trials of a killed training)."""
    from hifi_solver.files import process_alive

    host = socket.gethostname()
    running = client.search_runs([experiment_id], filter_string="attributes.status = 'RUNNING'", max_results=1000)
    orphans = [run.info.run_id for run in running if run.data.tags.get(HOST_TAG) == host
               and not process_alive(int(run.data.tags.get(PID_TAG, "0") or 0))]  # fmt: skip
    for run in running:
        if run.data.tags.get("mlflow.parentRunId") in orphans:
            orphans.append(run.info.run_id)
    for run_id in orphans:
        client.set_terminated(run_id, status="KILLED")


def log_dataset(mlflow: Any, data: Any, path: Path, *, context: str) -> None:
    """Log a loaded dataset store (its scalar table, with its digest) as an input of the active run."""
    import warnings

    from dataset.store import dataset_digest

    scalars = data.designs.drop(columns=["host"])
    with warnings.catch_warnings():
        # MLflow registers its local-file source under two schemes and warns that a local path
        # matches both; both are the same class, so the choice it announces is the right one.
        warnings.filterwarnings("ignore", message="The specified dataset source can be interpreted in multiple ways")
        # Its schema inference hints that integer columns cannot hold missing values; ours
        # (block, index, pid) never miss one.
        warnings.filterwarnings("ignore", message="Hint: Inferred schema contains integer column")
        dataset = mlflow.data.from_pandas(
            scalars, source=str(Path(path).resolve()), name=Path(path).name, digest=dataset_digest(data.designs)
        )
        mlflow.log_input(dataset, context=context)  # infers the schema, so inside the filter
