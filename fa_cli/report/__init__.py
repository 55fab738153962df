"""The report: read the database, aggregate seeds, compute statistics, write figures and tables.

A report reads only the database (jobs and metrics as the worker writes them),
so it works on a database copied from any machine, finished or not. It groups
jobs by condition (env, arch, frame stack, noise: a typed
:class:`~fa_cli.report.data.Condition`) and budget, and writes:

- figures (PNG and SVG, through :mod:`fa_cli.plots`): ``clean_<env>`` (paper
  Figs 2-3), ``noise_grid`` (Fig 4), ``stack_sweep``, ``ablation``, ``robustness``,
  ``diagnostics_<env>`` and ``attention_<job>``;
- tables: ``summary.md``, ``summary.csv``, ``summary.json``, ``versus.md``, ``ranking.md`` (the
  architectures in order where three or more ran a setting), ``diagnostics.md``
  (PPO's diagnostics late in training) and, with a claims file, ``claims.md`` and
  ``claims.json``;
- ``index.md``, linking all of them with a line on what each shows, what trained
  the jobs and what they cost (worker-hours against the plan's estimate).

One module per concern, in the order a report runs them:

- :mod:`fa_cli.report.data`: loading; jobs and metrics as typed records (rows read by column name);
- :mod:`fa_cli.report.stats`: t intervals, IQM, P(improvement), AUC and the
  per-condition summaries (the statistics' rules are in its docstring);
- :mod:`fa_cli.report.figures`: which figures exist for which conditions, drawn by :mod:`fa_cli.plots`;
- :mod:`fa_cli.report.tables`: Markdown, CSV and JSON tables, ``index.md`` and the terminal summary's cells.

This module holds :func:`build_report`, which runs them, and :class:`ReportResult`, what it returns.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fa_cli.report import claims
from fa_cli.report.claims_file import DEFAULT_ENDPOINTS, load_claims
from fa_cli.report.controls import write_controls
from fa_cli.report.diagnostics import load_diagnostics, write_late_table
from fa_cli.report.data import (
    METRICS, ComputeGroup, Condition, ReportError, Run, Sitting, load_compute, load_provenance, load_runs, load_sittings,
)
from fa_cli.report.figures import choose_attention, draw_figures
from fa_cli.report.stats import ConditionSummary, mark_collapsed, summarize
from fa_cli.report.tables import (
    write_index, write_ranking, write_tables, write_versus,
)
from fa_cli.db.engine import Store, open_store, unsound_jobs
from fa_cli.stages import ProgressCallback, tell

__all__ = [
    "Condition", "ConditionSummary", "ReportError", "ReportResult", "Run", "build_report"]


@dataclass
class ReportResult:
    """What :func:`build_report` wrote and computed.

    :param db: the database URL (password hidden)
    :param out_dir: the output folder
    :param metric: ``eval`` or ``train`` (what the learning curves show)
    :param conditions: one summary per condition and budget, in report order
    :param figures: figure name -> [PNG path, SVG path]
    :param skipped: figure name -> why it was not drawn
    :param tables: the summary tables (Markdown, CSV, JSON)
    :param index: ``index.md``
    :param status_counts: jobs per status over the whole database
    :param failed_jobs: id, condition, seed and first error line of each failed job
    :param attention_job: the job the attention figure shows, if any
    :param seconds: time taken
    :param provenance: the distinct software and machines that trained the jobs (:func:`load_provenance`)
    :param compute: what each env and arch's jobs cost (:func:`load_compute`)
    :param busy_seconds: wall time during which at least one attempt ran
    :param sittings: the run's stretches between stops (:func:`load_sittings`)
    :param skipped_rows: the job rows left out because fa cannot read them, one line each
        (:func:`fa_cli.db.engine.unsound_jobs`)
    """

    db: str
    out_dir: Path
    metric: str
    conditions: list[ConditionSummary]
    figures: dict[str, list[Path]]
    skipped: dict[str, str]
    tables: list[Path]
    index: Path
    status_counts: dict[str, int]
    failed_jobs: list[dict[str, Any]]
    attention_job: int | None
    seconds: float
    provenance: list[dict[str, Any]] = field(default_factory=list)
    claims: list[claims.ClaimResult] = field(default_factory=list)
    compute: list[ComputeGroup] = field(default_factory=list)
    busy_seconds: float = 0.0
    sittings: list[Sitting] = field(default_factory=list)
    skipped_rows: list[str] = field(default_factory=list)


def build_report(
    store: Store | str | None,
    out_dir: Path | str,
    *,
    metric: str = "eval",
    smoothing: int = 0,
    attention_job: int | None = None,
    seeds_required: int | None = None,
    claims_file: Path | str | None = None,
    progress: ProgressCallback | None = None,
) -> ReportResult:
    """Read the database and write figures, tables and ``index.md`` into ``out_dir``.

    Everything is read and checked before anything is written: an unusable database or a bad
    ``attention_job`` leaves no output folder behind.

    :param store: an open :class:`~fa_cli.db.engine.Store`, or a URL / path to open read-only
    :param out_dir: output folder (created)
    :param metric: the learning curves' ``eval`` (deterministic eval returns) or ``train`` (training
        episodes, in :data:`~fa_cli.report.data.TRAIN_BINS` bins a run); tables always use eval returns
    :param smoothing: trailing moving average over this many curve points (0 or 1: none)
    :param attention_job: job for the attention figure; None: the finished noisy one with the most evals
    :param seeds_required: seeds a condition should have (the "planned" count); None: as planned
    :param claims_file: a claims file (:mod:`fa_cli.report.claims`) to evaluate into ``claims.md``
    :param progress: told each stage (:mod:`fa_cli.stages`): reading, statistics, figures, tables
    :raises ReportError: no jobs, no metrics yet, bad arguments or an unusable attention job
    :raises StoreError: the database cannot be opened
    """
    started = time.perf_counter()
    _check_arguments(metric, smoothing, seeds_required)
    store = store if isinstance(store, Store) else open_store(store, create=False)
    out_dir = Path(out_dir)
    claim_list = load_claims(Path(claims_file)) if claims_file is not None else None
    tell(progress, "reading the database")
    runs = load_runs(store, metric)
    tell(progress, "statistics")
    conditions = summarize(runs, seeds_required)
    mark_collapsed(conditions, load_diagnostics(store, [r.job_id for c in conditions for r in c.used],
                                                ("train/explained_variance",)))
    attention = choose_attention(store, runs, attention_job)
    compute, busy_seconds = load_compute(store)
    claim_results = claims.evaluate(claim_list, conditions) if claim_list is not None else []
    if claim_results and max((c.planned for c in conditions), default=0) > claims.FIRST_SEEDS:  # seeds were added
        first = summarize([r for r in runs if r.seed < claims.FIRST_SEEDS])
        claims.attach_first_seeds(claim_results, claims.evaluate(claim_list, first))
    _check_writable(out_dir)
    tell(progress, "drawing figures")
    figures, skipped = draw_figures(store, conditions, attention, metric=metric, smoothing=smoothing, out_dir=out_dir)
    result = ReportResult(
        db=store.url, out_dir=out_dir, metric=metric, conditions=conditions, figures=figures,
        skipped=skipped, tables=[], index=out_dir / "index.md",
        status_counts=dict(sorted(Counter(r.status for r in runs).items())),
        failed_jobs=_failed_jobs(runs), attention_job=attention.run.job_id if attention else None, seconds=0.0,
        provenance=load_provenance(store), claims=claim_results,
        compute=compute, busy_seconds=busy_seconds, sittings=load_sittings(store), skipped_rows=unsound_jobs(store),
    )
    tell(progress, "writing tables")
    _write_tables(result, store, smoothing, claim_list, claims_file)
    result.seconds = time.perf_counter() - started
    return result


def _failed_jobs(runs: list[Run]) -> list[dict[str, Any]]:
    """The failed jobs, each with its error's last line."""
    return [
        {"job_id": r.job_id, "condition": r.condition.label, "seed": r.seed,
         "error": (r.error or "").strip().splitlines()[-1][:200] if (r.error or "").strip() else ""}
        for r in runs if r.status == "failed"
    ]


def _check_arguments(metric: str, smoothing: int, seeds_required: int | None) -> None:
    if metric not in METRICS:
        raise ReportError(f"unknown metric {metric!r}: use one of {', '.join(METRICS)}")
    if smoothing < 0:
        raise ReportError(f"smoothing must be >= 0 points (got {smoothing})")
    if seeds_required is not None and seeds_required < 1:
        raise ReportError(f"seeds_required must be >= 1 (got {seeds_required})")


def _check_writable(out_dir: Path) -> None:
    """Find an unwritable --out now, as one line, not half-way through the figures."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".fa-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ReportError(f"cannot write the report to {out_dir}: {exc.strerror or exc}; pass another --out") from None


def _write_tables(result: ReportResult, store: Store, smoothing: int, claim_list: Any, claims_file: Path | str | None
                  ) -> None:
    """Every table of the report, then ``index.md`` listing them."""
    result.tables = write_tables(result, smoothing)
    versus = write_versus(result)
    if versus is not None:
        result.tables.append(versus)
    ranked = write_ranking(result)
    if ranked is not None:
        result.tables.append(ranked)
    late = write_late_table(store, result.conditions, result.out_dir)
    if late is not None:
        result.tables.append(late)
    controls = write_controls(result.conditions, claim_list.primary if claim_list is not None else DEFAULT_ENDPOINTS[0],
                              result.out_dir)
    if controls is not None:
        result.tables.append(controls)
    if claim_list is not None:
        result.tables += claims.write(result.claims, Path(claims_file), result.out_dir, claim_list)
    write_index(result, smoothing)
