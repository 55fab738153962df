"""fa as a library: plan, train and read experiments from Python; the ``fa`` command calls these.

.. code-block:: python

    import fa_cli

    fa_cli.plan("jobs/smoke.toml", db="runs.sqlite")          # the jobs into the queue
    fa_cli.work(db="runs.sqlite", workers=2, exit_when_empty=True)
    frame = fa_cli.results("runs.sqlite")                      # one row per eval of each job

Nothing here needs rich or installs a signal handler: :func:`work` prints one line per event
(or hands them to a display of yours), and an interrupt (Ctrl-C, a notebook's stop button)
checkpoints and releases the running jobs as ``fa work``'s first Ctrl-C does.

Each function imports what it needs when it is called. Python imports this module before any
submodule of :mod:`fa_cli`, so whatever it imported at the top every ``fa`` command would pay
for: torch (2 s) for ``fa plan`` and ``fa status``, which never train.
"""

from __future__ import annotations

import contextlib
import sys
import types
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import pandas

    from fa_cli.db.engine import Store
    from fa_cli.planning.spec import PlannedJob
    from fa_cli.queue import PlanResult
    from fa_cli.report import ReportResult
    from fa_cli.stages import ProgressCallback
    from fa_cli.workers.pool import WorkerEvents

__all__ = ["Plan", "JobResult", "open_store", "plan", "work", "run_job", "report", "results"]


@dataclass(frozen=True)
class Plan:
    """What :func:`plan` did.

    :param jobs: the planned jobs, in the spec's order (a config planned twice is one job)
    :param result: per phase, the jobs added and already there, and the CPU-hours estimate
    :param target: the database written (its URL), or what a dry run compared against
    """

    jobs: list[PlannedJob]
    result: PlanResult
    target: str

    @property
    def phases(self) -> list[str]:
        """The spec's phases, in its order."""
        return list(dict.fromkeys(job.config.phase for job in self.jobs))


@dataclass(frozen=True)
class JobResult:
    """What :func:`run_job` did: which job it trained and how its attempt ended.

    :param job_id: the job's id
    :param outcome: ``done``, ``released``, ``cancelled``, ``lost`` or ``failed``
    :param error: the error's first line when it failed
    """

    job_id: int
    outcome: str
    error: str | None = None


def open_store(db: str | None = None, *, create: bool = True, upgrade: bool | None = None) -> Store:
    """Open fa's database.

    :param db: a SQLAlchemy URL or a SQLite path (default: ``$FA_DB``, else ``runs.sqlite``)
    :param create: create the file and its schema when there is none (else raise ``NoDatabase``)
    :param upgrade: upgrade an older schema in place (default: when ``create``)
    :returns: the :class:`~fa_cli.db.engine.Store`; ``store.dispose()`` closes it
    """
    from fa_cli.db.engine import open_store as _open_store

    return _open_store(db, create=create, upgrade=upgrade)


def plan(
    spec: str | Path,
    db: str | None = None,
    *,
    dry_run: bool = False,
    only: Sequence[str] = (),
    timesteps: int | None = None,
    seeds: int | None = None,
    rates_from: str | None = None,
) -> Plan:
    """Expand a curriculum spec into the job table (idempotent: planned jobs are not added twice).

    :param spec: the spec (TOML), e.g. ``jobs/smoke.toml``
    :param db: the database (see :func:`open_store`)
    :param dry_run: count and estimate only, write nothing (and skip the trial build of each policy,
        which imports torch)
    :param only: keep the jobs with ``KEY=VALUE`` (each a filter, as ``fa plan --only``)
    :param timesteps: override every phase's budget
    :param seeds: use seeds ``0..seeds-1`` in every phase
    :param rates_from: estimate CPU-hours from this database's finished attempts too (read only: never upgraded
        or written; :func:`fa_cli.planning.estimate.fit_costs`)
    :raises fa_cli.errors.SpecError: a bad spec, or no job matches ``only``
    """
    from fa_cli.db.engine import open_store as _open_store
    from fa_cli.errors import NoDatabase, SpecError
    from fa_cli.planning.estimate import CostFit, fit_costs
    from fa_cli.planning.spec import expand_spec
    from fa_cli.queue import add_jobs

    jobs = expand_spec(Path(spec), only=list(only), timesteps=timesteps, seeds=seeds, build=not dry_run)
    if not jobs:
        raise SpecError(f"{spec}: no job matches --only {' '.join(only)}; nothing was planned")
    if dry_run:  # compare with the database if there is one; write nothing
        try:
            store = _open_store(db, create=False)
            target = f"dry run against {store.url}, nothing written"
        except NoDatabase as exc:  # no database yet: count against none; an unreachable one is an error
            store, target = None, f"dry run, nothing written; {str(exc).split(':')[0]}"
    else:
        store = _open_store(db)
        target = store.url
    # Measured costs beat the plan-time ones: this database's own finished attempts, or rates_from's (read only).
    fits = [fit_costs(_open_store(rates_from, create=False, upgrade=False))] if rates_from else []
    if store is not None:
        fits.append(fit_costs(store))
    fit = CostFit({k: v for f in fits for k, v in f.rates.items()},
                  {k: v for f in fits for k, v in f.eval_episode_steps.items()})
    return Plan(jobs, add_jobs(store, jobs, dry_run=dry_run, fit=fit), target)


def work(
    db: str | None = None,
    *,
    workers: int = 1,
    max_jobs: int | None = None,
    exit_when_empty: bool = True,
    wait_for_leases: bool = True,
    lease_seconds: float | None = None,
    heartbeat_seconds: float | None = None,
    checkpoint_minutes: float | None = None,
    fault_patience: float | None = None,
    stop_after: float | None = None,
    display: WorkerEvents | None = None,
    handle_signals: bool = False,
) -> int:
    """Train queued jobs with worker processes (one core each) until the queue is done or a stop.

    :param db: the database (see :func:`open_store`)
    :param workers: worker processes
    :param max_jobs: stop after claiming this many jobs in all
    :param exit_when_empty: return when no job is claimable (else wait for new ones)
    :param wait_for_leases: with ``exit_when_empty``, wait for jobs whose leases may still expire
    :param lease_seconds: lease length (default :data:`fa_cli.config.DEFAULT_LEASE_SECONDS`)
    :param heartbeat_seconds: seconds between lease renewals, shorter than the lease
        (default :data:`fa_cli.config.DEFAULT_HEARTBEAT_SECONDS`)
    :param checkpoint_minutes: also checkpoint after this long without one (default: at eval points only)
    :param fault_patience: seconds to retry an unusable database (:data:`fa_cli.config.DEFAULT_FAULT_PATIENCE_SECONDS`)
    :param stop_after: seconds after which to stop as an interrupt does (checkpoint and release)
    :param display: gets the workers' events (default: one line each on stdout)
    :param handle_signals: install SIGINT, SIGTERM and SIGUSR2 handlers (``fa work`` does); without,
        a KeyboardInterrupt stops the workers cleanly
    :returns: 0, or 1 when a worker crashed or stopped on a database fault
    :raises fa_cli.errors.ConfigError: the heartbeat is not shorter than the lease
    """
    from fa_cli import config
    from fa_cli.db.engine import open_store as _open_store
    from fa_cli.errors import ConfigError, FaError
    from fa_cli.workers.faults import file_identity
    from fa_cli.workers.pool import run_workers
    from fa_cli.workers.loop import WorkOptions

    lease = config.DEFAULT_LEASE_SECONDS if lease_seconds is None else lease_seconds
    heartbeat = config.DEFAULT_HEARTBEAT_SECONDS if heartbeat_seconds is None else heartbeat_seconds
    if heartbeat >= lease:
        raise ConfigError(f"--heartbeat-seconds ({heartbeat}) must be shorter than --lease-seconds ({lease})")
    store = _open_store(db)  # fail fast, here, on a bad URL or schema
    url = store.engine.url.render_as_string(hide_password=False)
    store.dispose()
    options = WorkOptions(
        url, max_jobs, exit_when_empty, lease, heartbeat, None if checkpoint_minutes is None else checkpoint_minutes * 60.0,
        fault_patience=config.DEFAULT_FAULT_PATIENCE_SECONDS if fault_patience is None else fault_patience,
        db_identity=file_identity(url), wait_for_leases=wait_for_leases,
    )
    code = run_workers(options, workers, display=display, stop_after=stop_after, handle_signals=handle_signals)
    if url.startswith("sqlite") and code == 0:
        # The last connection to close, if it is a writing one, checkpoints the WAL and removes
        # it; the display's was read-only, so close one writing connection last.
        with contextlib.suppress(FaError):
            _open_store(url, create=False, upgrade=True).dispose()
    return code


def run_job(
    db: str | None = None,
    *,
    lease_seconds: float | None = None,
    heartbeat_seconds: float | None = None,
    checkpoint_minutes: float | None = None,
    on_progress: Callable[[Any], None] | None = None,
) -> JobResult | None:
    """Claim the next queued job and train it in this process: no worker process, no signal handler.

    The attempt is recorded as a worker's is (provenance, log, outcome); a failure fails the
    attempt (the job is queued again until its attempts run out) and is returned, not raised.

    :param db: the database (see :func:`open_store`)
    :param lease_seconds: lease length (default :data:`fa_cli.config.DEFAULT_LEASE_SECONDS`)
    :param heartbeat_seconds: seconds between lease renewals (default :data:`fa_cli.config.DEFAULT_HEARTBEAT_SECONDS`)
    :param checkpoint_minutes: also checkpoint after this long without one (default: at eval points only)
    :param on_progress: gets a :class:`fa_cli.training.callbacks.Progress` every few seconds
    :returns: the job and its outcome; None when no job was claimable
    """
    from fa_cli import config
    from fa_cli.db.engine import open_store as _open_store
    from fa_cli.workers.loop import run_attempt

    store = _open_store(db)
    try:
        return run_attempt(
            store,
            lease_seconds=config.DEFAULT_LEASE_SECONDS if lease_seconds is None else lease_seconds,
            heartbeat_seconds=config.DEFAULT_HEARTBEAT_SECONDS if heartbeat_seconds is None else heartbeat_seconds,
            checkpoint_seconds=None if checkpoint_minutes is None else checkpoint_minutes * 60.0,
            on_progress=on_progress,
            result=JobResult,
        )
    finally:
        store.dispose()


def report(
    db: Store | str | None = None,
    out: str | Path = "reports",
    *,
    metric: str = "eval",
    smoothing: int = 0,
    attention_job: int | None = None,
    claims_file: str | Path | None = None,
    progress: ProgressCallback | None = None,
) -> ReportResult:
    """Write the report (figures, tables, ``index.md``) of a database into a folder.

    :param db: the database (see :func:`open_store`), or an open store
    :param out: the output folder
    :param metric: learning curves of ``eval`` returns or of ``train`` episodes
    :param smoothing: moving average over this many curve points (0: none)
    :param attention_job: the job whose attention to plot (default: one fa picks)
    :param claims_file: a claims file (TOML) to evaluate into ``claims.md``
    :param progress: told each stage as it starts (:mod:`fa_cli.stages`)
    :returns: what was written and measured (:class:`fa_cli.report.ReportResult`)
    """
    from fa_cli.report import build_report

    claims = None if claims_file is None else Path(claims_file)
    return build_report(db, Path(out), metric=metric, smoothing=smoothing, attention_job=attention_job, claims_file=claims,
                        progress=progress)


def results(db: str | None = None, *, metric: str = "eval") -> pandas.DataFrame:
    """The runs of a database as a tidy pandas DataFrame: one row per curve point of each job.

    Columns: ``job_id``, ``phase``, ``env_id``, ``arch``, ``frame_stack``, ``noise_type``,
    ``noise_dims``, ``noise_mode``, ``seed``, ``status``, ``budget``, ``steps_done``, then
    ``timestep`` and ``value`` (an eval's mean return, or a training-episode bin's with
    ``metric="train"``). A job with no point yet has one row with ``timestep`` and ``value`` NaN.
    A job row fa cannot read (a hand edit, another program's write) is left out with a
    ``UserWarning`` naming it, as ``fa status`` names it; ``frame.attrs["skipped_rows"]`` lists them.

    :param db: the database (see :func:`open_store`); opened read-only
    :param metric: ``eval`` or ``train`` (as :func:`fa_cli.report.data.load_runs` reads them)
    :raises fa_cli.errors.FaError: no database, no jobs, or no metrics of that kind
    """
    import warnings

    import pandas as pd

    from fa_cli.db.engine import open_store as _open_store
    from fa_cli.db.engine import unsound_jobs
    from fa_cli.report.data import load_runs

    store = _open_store(db, create=False)
    try:
        runs = load_runs(store, metric=metric)
        skipped = unsound_jobs(store)
    finally:
        store.dispose()
    for name in skipped:
        warnings.warn(f"skipped {name}", stacklevel=2)
    rows = []
    for run in runs:
        c = run.condition
        base = {"job_id": run.job_id, "phase": run.phase, "env_id": c.env_id, "arch": c.arch, "frame_stack": c.frame_stack,
                "noise_type": c.noise_type, "noise_dims": c.noise_dims, "noise_mode": c.noise_mode, "seed": run.seed,
                "status": run.status, "budget": run.budget, "steps_done": run.steps_done}
        xs, ys = (run.train_t, run.train_y) if metric == "train" else (run.eval_t, run.eval_y)
        points = list(zip(xs.tolist(), ys.tolist(), strict=True)) or [(float("nan"), float("nan"))]
        rows.extend({**base, "timestep": t, "value": y} for t, y in points)
    frame = pd.DataFrame(rows)
    frame.attrs["skipped_rows"] = skipped
    return frame


class _Library(types.ModuleType):
    """This package's module type: an API name stays the function when a subpackage of the same
    name is imported (Python sets each submodule on its package: ``import fa_cli.report`` would
    otherwise replace :func:`report`). The subpackage itself stays ``sys.modules["fa_cli.report"]``."""

    def __setattr__(self, name: str, value: Any) -> None:
        if name in __all__ and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Library
