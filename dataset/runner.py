"""Running the solver over many designs: local processes or Dask, failures as rows (docs/model.md 5).

:func:`run_designs` runs :class:`DesignTask` s and yields one row per design as it finishes,
never raising for a design's sake:

- local (default): ``concurrent.futures`` processes (spawned, so no thread or lock state is
  inherited), one per core, at most one design in flight per process. If a process dies (a
  crash, an out-of-memory kill) the pool breaks; the designs in flight are then rerun one at a
  time in a fresh single-process pool, so the culprit is found and recorded as ``crashed``
  while the innocent ones complete, and a new pool takes the rest.
- Dask (``scheduler`` an address, or ``"local"`` for a loopback LocalCluster): one task per
  design. A task whose worker dies is rerun by Dask at most ``allowed-failures`` = 1 more time;
  after that it is recorded as ``worker_lost``. A LocalCluster is configured so (and with one
  task per worker thread, so a worker's death can only count against the design it was
  running); an external scheduler must be started with
  ``distributed.scheduler.allowed-failures: 1`` itself.

Each design runs with one BLAS/OpenMP thread (threadpoolctl), so a result does not depend on
where it ran. The
solver's wall-clock limit (``numerics.wall_time_limit``) is enforced inside ``simulate_cycle``;
its failures come back as ``failed`` or ``timeout`` rows with the solver's reason.

:func:`generate` ties it together: sample, skip the ids already stored, run, store.
"""

from __future__ import annotations

import logging
import math
import os
import socket
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dataset.design_space import DesignSpace, default_design_space

__all__ = [
    "DesignTask",
    "Generation",
    "Plan",
    "generate",
    "plan_generation",
    "prepare_tables",
    "run_design",
    "run_designs",
    "run_generation",
]

log = logging.getLogger("tlocr.dataset")

Simulate = Callable[[Any], Any]


@dataclass(frozen=True)
class DesignTask:
    """One design to run: its row ``id``, place in the sample, values (in ``space.paths`` order),
    the base case the values are set on, and where it came from (``dataset.store.SOURCES``)."""

    id: str
    block: int
    index: int
    values: tuple[float, ...]
    space: DesignSpace
    base: Any
    source: str = "lhs"
    sensitivities: tuple[str, ...] = ()  # fields whose derivatives the row also holds (the run's tangent)


def _default_simulate(case: Any) -> Any:
    from hifi_solver import simulate_cycle

    return simulate_cycle(case)


def _row(task: DesignTask, status: str, reason: str, summary: dict[str, float], curves: dict[str, Any]) -> dict:
    return {
        "id": task.id,
        "block": task.block,
        "index": task.index,
        "status": status,
        "reason": reason,
        "source": task.source,
        **dict(zip(task.space.paths, task.values, strict=True)),
        **{key: float(value) for key, value in summary.items()},
        **curves,
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "finished_at": time.time(),
    }


def _failure_row(task: DesignTask, status: str, reason: str, wall_time: float = float("nan")) -> dict:
    from hifi_solver.results import CycleResult

    failed = CycleResult.failed(task.base.numerics.output_points, reason, {"wall_time": wall_time})
    return _row(task, status, reason, failed.summary(), failed.curves)


def run_design(task: DesignTask, simulate: Simulate | None = None) -> dict:
    """Run one design; a row, whatever happens inside (an exception becomes a ``failed`` row).

    With the task's ``sensitivities`` the design runs with its tangent (simulate_cycle's
    ``sensitivities``): the row also holds the derivatives (dataset.store.sensitivity_columns),
    NaN with the reason where they could not be computed; the design's own result stands."""
    from hifi_solver.threads import one_thread

    simulate = _default_simulate if simulate is None else simulate
    started = time.perf_counter()
    derivatives: dict[str, float] = {}
    why_not = ""
    try:
        with one_thread():
            case = task.space.case(task.values, task.base)
            if task.sensitivities:
                result, derivatives, why_not = _with_sensitivities(case, task.sensitivities)
            else:
                result = simulate(case)
    except Exception as error:  # a design's failure is data, never the batch's end
        return _failure_row(task, "failed", f"{type(error).__name__}: {error}", time.perf_counter() - started)
    if result.converged:
        status = "ok"
    elif result.timed_out:
        status = "timeout"
    else:
        status = "failed"
    summary, reason = result.summary(), result.reason
    if task.sensitivities and result.converged:
        summary = {**summary, **derivatives}
        reason = why_not
    return _row(task, status, reason, summary, result.curves)


def _with_sensitivities(case: Any, paths: tuple[str, ...]) -> tuple[Any, dict[str, float], str]:
    """The design's result, d(learned scalar)/d(field) for ``paths`` (dataset.store's columns) and
    why some are NaN ("" if none is): a field the tangent refuses for this design (a field at 0
    that is not a length) runs the design plainly with NaN derivatives."""
    from dataset.store import sensitivity_columns
    from hifi_solver import simulate_cycle

    columns = sensitivity_columns(paths)
    try:
        result = simulate_cycle(case, sensitivities=paths)
    except ValueError as refused:
        return simulate_cycle(case), {column: math.nan for column, _, _ in columns}, f"sensitivities: {refused}"
    found = result.sensitivities
    if found is None:  # the run failed: no derivatives to hold
        return result, {column: math.nan for column, _, _ in columns}, ""
    derivatives = {column: float(found.derivatives[path][name]) for column, path, name in columns}
    why_not = ""
    if found.failures:
        why_not = "sensitivities: " + "; ".join(f"{path}: {reason}" for path, reason in found.failures.items())
    return result, derivatives, why_not


def prepare_tables(base: Any) -> None:
    """Build the base case's surface tables and the compiled solver kernels into their disk caches
    before designs fan out.

    No design variable of a space changes the surface, liner or ring modulus, so every design
    reads these tables; built once here, workers load them (and the kernels) instead of building
    them in every process.
    """
    from hifi_solver.dynamics.cycle import prepare

    prepare(base)


# -- local processes ----------------------------------------------------------------------------


# How often a worker looks for its parent. A worker whose parent was killed (kill -9 of the
# command) would otherwise wait for tasks forever on a pipe that no one writes to; it ends within
# this time instead, and the resource tracker with it (its pipe then has no writer left).
PARENT_POLL_SECONDS = 0.5


def end_with_parent(parent: int) -> None:
    """End this process (exit status 1) as soon as ``parent`` [pid] is no longer its parent, from
    a daemon thread that looks every PARENT_POLL_SECONDS. Polling rather than the kernel's
    parent-death signal, which fires when the parent's spawning *thread* ends."""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_SECONDS)
        os._exit(1)

    threading.Thread(target=watch, name="tlocr-parent-watch", daemon=True).start()


def _init_worker(cache_dir: str | None, parent: int) -> None:
    end_with_parent(parent)
    # Thread counts are set per design by threadpoolctl (run_design): environment variables
    # would come too late here, numpy is loaded by the time an initializer runs.
    if cache_dir is not None:
        os.environ["TLOCR_CACHE_DIR"] = cache_dir


def _pool(workers: int, cache_dir: str | None) -> Any:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_worker,
        initargs=(cache_dir, os.getpid()),
    )


class SolverPool:
    """Solver processes kept open between calls of :func:`add_designs`, for a caller that solves
    many small batches (the optimisation loop): starting the processes and importing the solver
    costs seconds a batch, more than the solves of a batch of two.
    A context manager; ``workers`` processes (default one per core), started at the first batch.
    A pool that breaks (a process died) is replaced at the next batch."""

    def __init__(self, workers: int | None = None) -> None:
        self.workers = check_workers(workers)
        self._executor: Any = None
        self._cache_dir: str | None = None

    def executor(self, cache_dir: str | None) -> Any:
        if self._executor is None or cache_dir != self._cache_dir:
            self.close()
            self._executor, self._cache_dir = _pool(self.workers, cache_dir), cache_dir
        return self._executor

    def discard(self) -> None:
        """Forget a broken pool (its processes are gone)."""
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
        self._executor = None

    def close(self) -> None:
        self.discard()

    def __enter__(self) -> SolverPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _run_local(tasks: Sequence[DesignTask], workers: int, simulate: Simulate | None, cache_dir: str | None,
               pool: SolverPool | None = None):  # fmt: skip
    owned = pool is None
    pool = SolverPool(workers) if owned else pool
    try:
        yield from _run_pooled(list(reversed(tasks)), pool, simulate, cache_dir)
    finally:
        if owned:
            pool.close()


def _run_pooled(pending: list[DesignTask], pool: SolverPool, simulate: Simulate | None, cache_dir: str | None
                ) -> Iterator[dict]:  # fmt: skip
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    workers = pool.workers
    while pending:
        in_flight: dict[Any, DesignTask] = {}
        broken = False
        executor = pool.executor(cache_dir)
        while pending or in_flight:
            # One design per process and one waiting, so that a process never waits for this one
            # to store a row; when the pool breaks, these are the suspects (each rerun alone).
            while pending and len(in_flight) < workers + 1:
                task = pending.pop()
                in_flight[executor.submit(run_design, task, simulate)] = task
            done, _ = wait(in_flight, return_when=FIRST_COMPLETED)
            for future in done:
                try:
                    row = future.result()
                except BrokenProcessPool:
                    broken = True
                    continue
                del in_flight[future]
                yield row
            if broken:
                break
        if broken:
            pool.discard()
            for future in [f for f in in_flight if f.done() and f.exception() is None]:
                yield future.result()  # finished before the pool broke: not a suspect
                del in_flight[future]
            suspects = list(in_flight.values())
            log.warning("a solver process died; rerunning its %d in-flight design(s) one at a time", len(suspects))
            for task in suspects:
                yield _run_alone(task, simulate, cache_dir)


def _run_alone(task: DesignTask, simulate: Simulate | None, cache_dir: str | None) -> dict:
    from concurrent.futures.process import BrokenProcessPool

    started = time.perf_counter()
    with _pool(1, cache_dir) as pool:
        try:
            return pool.submit(run_design, task, simulate).result()
        except BrokenProcessPool:
            return _failure_row(
                task, "crashed", "the solver process died running this design", time.perf_counter() - started
            )


# -- Dask -------------------------------------------------------------------------------------


def _run_dask(
    tasks: Sequence[DesignTask], scheduler: str, workers: int, simulate: Simulate | None, temporary: Path
) -> Iterator[dict]:
    import dask
    from distributed import Client, KilledWorker, LocalCluster, as_completed

    temporary.mkdir(parents=True, exist_ok=True)
    settings = {
        "temporary-directory": str(temporary),
        "distributed.scheduler.allowed-failures": 1,
        # One task per worker thread: a dying worker then takes only its own design's count.
        "distributed.scheduler.worker-saturation": 1.0,
    }
    with dask.config.set(settings):
        if scheduler == "local":
            from hifi_solver.disk_cache import cache_dir

            cluster = LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address=None,
                env={"TLOCR_CACHE_DIR": str(cache_dir()), "DASK_TEMPORARY_DIRECTORY": str(temporary)},
            )
        else:
            cluster = None
        try:
            with Client(cluster if cluster is not None else scheduler) as client:
                futures = {client.submit(run_design, task, simulate, key=f"design-{task.id}"): task for task in tasks}
                for future in as_completed(futures):
                    task = futures[future]
                    try:
                        row = future.result()
                    except KilledWorker:
                        row = _failure_row(task, "worker_lost", "the Dask worker running this design died twice")
                    except Exception as error:  # run_design returns failures; this is the engine's own
                        row = _failure_row(task, "crashed", f"Dask: {type(error).__name__}: {error}")
                    future.release()
                    yield row
        finally:
            if cluster is not None:
                cluster.close()


def run_designs(
    tasks: Sequence[DesignTask],
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    simulate: Simulate | None = None,
    progress: bool | None = None,
    temporary: str | os.PathLike[str] | None = None,
    pool: SolverPool | None = None,
) -> Iterator[dict]:
    """Yield a row per task as designs finish (in completion order).

    ``workers``: local processes (default one per core), or LocalCluster workers with
    ``scheduler="local"``; ``scheduler``: None (local processes), "local" or a Dask scheduler
    address (``tcp://host:port``); ``simulate``: case -> CycleResult (default
    ``simulate_cycle``; must be picklable); ``progress``: False for none, else
    (:func:`hifi_solver.progress.progress_reporter`) a tqdm bar with rate and ETA on a terminal
    and plain lines in a log, once the runs have taken a few seconds; ``temporary``: Dask's
    temporary folder.
    """
    import contextlib

    from hifi_solver.disk_cache import cache_dir
    from hifi_solver.progress import progress_reporter

    workers = check_workers(workers)
    if scheduler is None:
        rows: Iterable[dict] = _run_local(tasks, workers, simulate, str(cache_dir()), pool)
    else:
        folder = Path(temporary) if temporary is not None else Path.cwd() / ".dask"
        rows = _run_dask(tasks, scheduler, workers, simulate, folder)
    shown = (contextlib.nullcontext(lambda steps: None) if progress is False
             else progress_reporter(len(tasks), "solver runs", unit="design"))  # fmt: skip
    with shown as advance:
        for row in rows:
            advance(1)
            yield row


def check_workers(workers: int | None) -> int:
    """The number of worker processes: ``workers``, or the CPUs this process may use for None."""
    if workers is None:
        return max(1, len(os.sched_getaffinity(0)))
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers = {workers!r} is not allowed: expected an integer >= 1")
    return workers


# -- what a generation will cost -----------------------------------------------------------------

# Measured on the 2-core development machine: benchmarks/bench_dataset.py solves 5 204 designs an
# hour on 2 processes when each builds its section model (1.4 s a design and process); the plan
# holds 21 kB a design (tracemalloc of plan_generation, 2 000 designs); the space-filling Latin
# hypercube (scipy's random-cd) grows as n^2: 12.4 s for 4 000 designs of the default space, 43.4 s
# for 8 000.
DESIGN_SECONDS = 1.4
PLAN_BYTES_PER_DESIGN = 21e3
SAMPLE_SECONDS_PER_DESIGN_SQUARED = 6.8e-7
# A design with its tangent costs 1 + this times the fields plain runs: 5.4 for the default
# space's 11 (docs/benchmarks/sensitivities/bench_sensitivities.json, 5.43).
TANGENT_RUNS_PER_FIELD = 0.4
# A dataset is long by nature (it shows progress and resumes), so only a week of solving is too
# long to start without --allow-large; a larger one is better grown in blocks with --extend.
GENERATION_MAX_SECONDS = 7 * 86400.0


def generation_cost(designs: int, workers: int, *, runs_per_design: float = 1.0) -> Any:
    """The estimated :class:`hifi_solver.cost.Cost` of sampling, planning and solving ``designs`` on
    ``workers``, ``runs_per_design`` cycles each (more with sensitivities)."""
    from hifi_solver.cost import Cost

    seconds = SAMPLE_SECONDS_PER_DESIGN_SQUARED * designs**2 + DESIGN_SECONDS * runs_per_design * designs / workers
    return Cost(seconds, designs * PLAN_BYTES_PER_DESIGN, f"{designs} designs on {workers} processes",
                max_seconds=GENERATION_MAX_SECONDS)  # fmt: skip


# -- a whole generation -------------------------------------------------------------------------


@dataclass(frozen=True)
class Generation:
    """What one :func:`generate` call did.

    ``designs``: designs in the store's sample (all blocks); ``skipped``: already stored before
    this call; ``counts``: status -> rows written by this call; ``seconds``: its wall time [s];
    ``design_seconds``: wall time of each design it ran [s]; ``discrepancy``: centred L2
    discrepancy of the whole sample.
    """

    path: Path
    designs: int
    skipped: int
    counts: dict[str, int]
    seconds: float
    design_seconds: tuple[float, ...]
    discrepancy: float
    metadata: dict[str, Any] = field(repr=False)

    @property
    def simulated(self) -> int:
        return sum(self.counts.values())


@dataclass(frozen=True)
class Plan:
    """A checked generation, not yet run: where, with what metadata, and every design of the sample."""

    out: Path
    metadata: dict[str, Any]
    tasks: tuple[DesignTask, ...]
    base: Any
    workers: int
    scheduler: str | None
    discrepancy: float


def plan_generation(
    out: str | os.PathLike[str],
    *,
    n: int,
    seed: int,
    space: DesignSpace | None = None,
    base: Any = None,
    extend: int = 0,
    workers: int | None = None,
    scheduler: str | None = None,
    allow_large: bool = False,
    sensitivities: bool = False,
) -> Plan:
    """Check a generation's inputs against each other and against the store ``out``; writes nothing.

    ``sensitivities``: every row also holds the learned scalars' derivatives with respect to the
    space's variables (dataset.store.sensitivity_metadata; the design's run with its tangent,
    1 + TANGENT_RUNS_PER_FIELD plain runs per variable).
    Raises ValueError naming the argument for a bad ``n``, ``seed``, ``extend``, ``workers``, a
    space corner that is not a valid case, an ``out`` that exists but is not a store, a store
    with a damaged part or made with another space, seed, n, solver version, base case or choice
    of sensitivities, and a generation whose :func:`generation_cost` is too large (unless ``allow_large``).
    """
    from dataset.sampling import sample_blocks
    from dataset.store import METADATA, check_compatible, check_parts, design_id, new_metadata, read_metadata
    from hifi_solver import __version__
    from hifi_solver.case import default_case

    space = default_design_space() if space is None else space
    base = default_case() if base is None else base
    for name, value, least in (("n", n, 1), ("seed", seed, 0), ("extend", extend, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ValueError(f"{name} = {value!r} is not allowed: expected an integer >= {least}")
    workers = check_workers(workers)
    space.check_corners(base)
    out = Path(out)
    wanted = new_metadata(space, base, seed, [n], sensitivities=sensitivities)
    if (out / METADATA).exists():
        metadata = read_metadata(out)
        check_parts(out)
        check_compatible(metadata, wanted, out)
        metadata["blocks"] = [*metadata["blocks"], *([extend] if extend else [])]
    else:
        if extend:
            raise ValueError(f"extend = {extend}: {str(out)!r} holds no dataset to extend")
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise ValueError(f"out = {str(out)!r} is not allowed: it exists and is not a dataset store")
        metadata = wanted
    metadata["n"] = sum(metadata["blocks"])
    derivative_paths = tuple((metadata.get("sensitivities") or {}).get("paths", ()))
    if derivative_paths:
        from hifi_solver.dynamics.sensitivity import check_paths

        check_paths(base, derivative_paths)  # before any design runs: a count, a table's field, ...
    runs_per_design = 1 + TANGENT_RUNS_PER_FIELD * len(derivative_paths)
    cost = generation_cost(metadata["n"], workers, runs_per_design=runs_per_design)
    if cost.too_large() and not allow_large:
        raise ValueError(f"n = {metadata['n']}: {cost.describe()}, over the limit (a week, or half this "
                         "machine's memory); grow it with --extend, or give --allow-large to go ahead")  # fmt: skip
    metadata.setdefault("generations", []).append(
        {
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "package_version": __version__,
            "git_commit": wanted["git_commit"],
            "workers": workers,
            "scheduler": scheduler or "local processes",
        }
    )
    sample = sample_blocks(space, seed, metadata["blocks"])
    tasks: dict[str, DesignTask] = {}
    for values, block, index in zip(sample.values, sample.block, sample.index, strict=True):
        values = tuple(float(v) for v in values)
        key = design_id(values, space, metadata["solver_config_digest"], metadata["solver_version"])
        tasks.setdefault(key, DesignTask(key, int(block), int(index), values, space, base,
                                         sensitivities=derivative_paths))  # fmt: skip
    return Plan(out, metadata, tuple(tasks.values()), base, workers, scheduler, sample.discrepancy)


def run_generation(
    plan: Plan,
    *,
    simulate: Simulate | None = None,
    prepare: Callable[[Any], None] | None = prepare_tables,
    flush_rows: int = 4,
    flush_seconds: float = 30.0,
    progress: bool | None = None,
) -> Generation:
    """Run the designs of ``plan`` not yet in its store, storing each as it finishes.

    ``prepare(base)`` runs once before the designs fan out (default: build the surface tables;
    None skips it). Rows go to a new part every ``flush_rows`` designs or ``flush_seconds`` [s].
    Raises :class:`dataset.store.StoreLocked` if another process writes the store.
    """
    from dataset.store import StoreWriter, stored_ids

    _check_real_solver(plan.metadata, simulate)
    started = time.perf_counter()
    counts: dict[str, int] = {}
    design_seconds = []
    with StoreWriter(plan.out, plan.metadata, flush_rows=flush_rows, flush_seconds=flush_seconds) as writer:
        done = stored_ids(plan.out)
        todo = [task for task in plan.tasks if task.id not in done]
        log.info(
            "%s: %d designs, %d stored, %d to run", plan.out, len(plan.tasks), len(plan.tasks) - len(todo), len(todo)
        )
        if todo and prepare is not None:
            prepare(plan.base)
        rows = run_designs(
            todo,
            workers=plan.workers,
            scheduler=plan.scheduler,
            simulate=simulate,
            progress=progress,
            temporary=plan.out / ".dask",
        )
        for row in rows:
            writer.add(row)
            counts[row["status"]] = counts.get(row["status"], 0) + 1
            design_seconds.append(row["wall_time"])
    return Generation(
        path=plan.out,
        designs=len(plan.tasks),
        skipped=len(plan.tasks) - len(todo),
        counts=counts,
        seconds=time.perf_counter() - started,
        design_seconds=tuple(design_seconds),
        discrepancy=plan.discrepancy,
        metadata=plan.metadata,
    )


def generate(
    out: str | os.PathLike[str],
    *,
    n: int,
    seed: int,
    space: DesignSpace | None = None,
    base: Any = None,
    extend: int = 0,
    workers: int | None = None,
    scheduler: str | None = None,
    simulate: Simulate | None = None,
    prepare: Callable[[Any], None] | None = prepare_tables,
    flush_rows: int = 4,
    flush_seconds: float = 30.0,
    progress: bool | None = None,
    sensitivities: bool = False,
) -> Generation:
    """Generate (or resume, or extend) the dataset store ``out``: :func:`plan_generation` then
    :func:`run_generation`; see those for the arguments.

    ``n`` designs of ``space`` (default docs/model.md 3.11) drawn with ``seed`` around ``base`` (default
    the default case). On an existing store the designs not yet stored are run; ``extend`` > 0
    adds a block of that many designs first (rerun without ``extend`` to resume an interrupted
    extension).
    """
    plan = plan_generation(out, n=n, seed=seed, space=space, base=base, extend=extend, workers=workers,
                           scheduler=scheduler, sensitivities=sensitivities)  # fmt: skip
    return run_generation(
        plan, simulate=simulate, prepare=prepare, flush_rows=flush_rows, flush_seconds=flush_seconds, progress=progress
    )


# -- designs chosen elsewhere (optimisation candidates) ---------------------------------------------

OPTIMISATION_BLOCK = -1  # the block of rows that were not sampled from the space


def _check_real_solver(metadata: dict[str, Any], simulate: Simulate | None) -> None:
    """Refuse a stand-in ``simulate`` for a store with sensitivities (ValueError)."""
    if metadata.get("sensitivities") and simulate is not None:
        raise ValueError("simulate: a store with sensitivities needs the real solver (its tangent runs with the "
                         "solver's steps), not a stand-in")  # fmt: skip


def add_designs(
    out: str | os.PathLike[str],
    values: Any,
    *,
    source: str = "optimisation",
    workers: int | None = None,
    scheduler: str | None = None,
    simulate: Simulate | None = None,
    prepare: Callable[[Any], None] | None = prepare_tables,
    progress: bool | None = None,
    pool: SolverPool | None = None,
) -> list[dict]:
    """Simulate designs (k, d) [the store's variables, their units] into the existing store ``out``
    as rows of ``source``; returns their rows in the order given. ``pool``: see :func:`run_designs`.

    The designs run on the store's base case and solver configuration, so their ids are those a
    sample would give them; designs already stored are not run again (a rerun resumes). Their
    block is OPTIMISATION_BLOCK and their index counts the store's rows of that block. A store
    with sensitivities gets them in these rows too (the real solver only).
    """
    import numpy as np

    from dataset.store import SOURCES, StoreWriter, base_case, design_id, load_dataset, read_metadata

    if source not in SOURCES:
        raise ValueError(f"source = {source!r} is not allowed: expected one of {', '.join(SOURCES)}")
    out = Path(out)
    metadata = read_metadata(out)
    space = DesignSpace.from_dict(metadata["space"])
    values = np.atleast_2d(np.asarray(values, dtype=float))
    if values.shape[1] != space.dimension:
        raise ValueError(f"values has {values.shape[1]} columns; the store's space has {space.dimension}")
    base = base_case(metadata, str(out))
    derivative_paths = tuple((metadata.get("sensitivities") or {}).get("paths", ()))
    _check_real_solver(metadata, simulate)
    stored = load_dataset(out, curves=False).designs
    start = int((stored["block"] == OPTIMISATION_BLOCK).sum())
    ids = [design_id(tuple(map(float, row)), space, metadata["solver_config_digest"], metadata["solver_version"])
           for row in values]  # fmt: skip
    known = set(stored["id"])
    tasks: dict[str, DesignTask] = {}
    for row, key in zip(values, ids, strict=True):
        if key not in known and key not in tasks:
            index = start + len(tasks)
            tasks[key] = DesignTask(key, OPTIMISATION_BLOCK, index, tuple(map(float, row)), space, base, source,
                                    sensitivities=derivative_paths)  # fmt: skip
    rows = {}
    if tasks:
        if prepare is not None:
            prepare(base)
        with StoreWriter(out, metadata, flush_rows=1) as writer:
            for row in run_designs(list(tasks.values()), workers=workers, scheduler=scheduler, simulate=simulate,
                                   progress=progress, temporary=out / ".dask", pool=pool):  # fmt: skip
                writer.add(row)
                rows[row["id"]] = row
    if len(rows) < len(set(ids)):
        frame = load_dataset(out, curves=False).designs.set_index("id")
        rows |= {key: frame.loc[key].to_dict() | {"id": key} for key in ids if key not in rows}
    return [rows[key] for key in ids]
