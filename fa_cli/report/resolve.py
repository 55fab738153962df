"""``fa plan --resolve CLAIMS``: the seeds that would decide each inconclusive claim, planned.

For every claim that is inconclusive on its primary endpoint, :func:`fa_cli.report.claims.evaluate`
gives the seeds per condition at which an effect of the observed size, with the observed
seed-to-seed spread, is decided at 80% power. Each condition of such a claim is raised to the largest
target any of its claims needs, up to ``max_seeds``; a claim that needs more is listed and left alone.
The new jobs copy an existing job of the condition (its config at the condition's largest budget)
with the next unused seeds, so they differ from the stored ones only in their seed.

The target is fixed from the table as it is, before the runs: a claim is then read once, when its
seeds are in. Adding seeds until an interval clears its bound (watching results come in) would make
the 95% intervals cover far less than 95%.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from sqlalchemy import select

from fa_cli.config import JobConfig
from fa_cli.report import claims as claims_mod
from fa_cli.report.claims_file import load_claims
from fa_cli.report.data import load_runs
from fa_cli.report.stats import summarize
from fa_cli.db.engine import Store
from fa_cli.db.models import Job
from fa_cli.db.engine import open_store
from fa_cli.planning.estimate import CostModel, fit_costs
from fa_cli.planning.spec import PlannedJob
from fa_cli.queue import add_jobs
from fa_cli.report.data import Condition


@dataclass
class Resolution:
    """What resolving a claims file would plan.

    :param targets: condition label -> seeds it should have (only conditions that gain seeds)
    :param planned: the new jobs (:class:`fa_cli.planning.spec.PlannedJob`)
    :param by_claim: claim id -> (seeds needed per condition or None, planned: True / False)
    :param waiting: inconclusive claims whose conditions have planned seeds still to finish (left alone)
    """

    targets: dict[str, int] = field(default_factory=dict)
    planned: list = field(default_factory=list)
    by_claim: dict[str, tuple[int | None, bool]] = field(default_factory=dict)
    waiting: list[str] = field(default_factory=list)  # inconclusive claims whose planned seeds have not finished


def resolve(store: Store, claims_file: Path, max_seeds: int) -> Resolution:
    """The seeds each inconclusive claim needs, as new jobs (nothing is written here)."""
    claim_list = load_claims(Path(claims_file))
    conditions = summarize(load_runs(store))
    results = claims_mod.evaluate(claim_list, conditions)
    out = Resolution()
    for r in results:
        if r.verdict != "inconclusive":
            continue
        if r.why.startswith("short of seeds"):  # its seeds are planned already: read it when they are in
            out.waiting.append(r.claim.id)
            continue
        needed = r.seeds_needed
        fits = needed is not None and needed <= max_seeds
        out.by_claim[r.claim.id] = (needed, fits)
        if not fits:
            continue
        for a, b in r.claim.strata:
            for ref in (a, b):
                if ref is not None:
                    out.targets[ref.condition] = max(out.targets.get(ref.condition, 0), needed)
    with store.read() as conn:
        rows = conn.execute(
            select(Job.id, Job.env_id, Job.arch, Job.frame_stack, Job.noise_type, Job.noise_dims, Job.noise_mode,
                   Job.seed, Job.status, Job.timesteps, Job.config, Job.priority, Job.max_attempts).order_by(Job.id)
        ).all()
    by_label: dict[str, list] = {}
    for row in rows:
        summary = next((c for c in conditions if c.job_ids and row.id in c.job_ids), None)
        if summary is not None:
            by_label.setdefault(summary.condition.label, []).append(row)
    for label, target in sorted(out.targets.items()):
        members = [row for row in by_label.get(label, []) if row.status != "cancelled"]
        if not members:
            continue
        budget = max(row.timesteps for row in members)
        members = [row for row in members if row.timesteps == budget]
        template = JobConfig.from_dict(members[0].config)
        used = {row.seed for row in members}
        seed = 0
        while len(used) < target:
            if seed not in used:
                used.add(seed)
                out.planned.append(PlannedJob.of(replace(template, seed=seed, phase=template.phase),
                                                 priority=members[0].priority, max_attempts=members[0].max_attempts))
            seed += 1
    out.targets = {label: n for label, n in out.targets.items() if len(by_label.get(label, [])) < n}
    return out


def plan_command(claims_file: Path, db: str | None, *, max_seeds: int, dry_run: bool, console) -> None:
    """``fa plan --resolve``: plan (or, dry, count) the seeds of :func:`resolve`, with their CPU-hours."""
    from rich.table import Table

    store = open_store(db, create=False)  # the claims are read from runs that exist: no new database
    if not dry_run:
        store = open_store(db)
    res = resolve(store, claims_file, max_seeds)
    fit = fit_costs(store)
    result = add_jobs(store, res.planned, dry_run=dry_run, fit=fit)
    verb = "would add" if dry_run else "added"
    table = Table(title=f"fa plan --resolve {claims_file} --max-seeds {max_seeds} ({store.url}"
                        + (", dry run, nothing written)" if dry_run else ")"))
    for name in ("condition", "seeds now", "target", verb, "CPU-hours"):
        table.add_column(name, justify="left" if name == "condition" else "right")
    model = CostModel(fit)
    by_label: dict[str, list[float]] = {}
    for job in res.planned:
        c = job.config
        label = Condition(c.env_id, c.arch, c.frame_stack, c.noise.type, c.noise.dims, c.noise.mode).label
        by_label.setdefault(label, []).append(model.job_cost(c).total / 3600.0)
    for label, hours in sorted(by_label.items()):
        target = res.targets.get(label, len(hours))
        table.add_row(label, str(target - len(hours)), str(target), str(len(hours)), f"{sum(hours):.1f}")
    table.add_row("[bold]total", "", "", str(sum(result.added.values())), f"{sum(result.cpu_hours.values()):.1f}")
    console.print(table)
    over = sorted((cid, n) for cid, (n, fits) in res.by_claim.items() if not fits)
    fitting = sorted(cid for cid, (_, fits) in res.by_claim.items() if fits)
    console.print(f"{len(fitting)} inconclusive claim(s) resolvable within {max_seeds} seeds; "
                  f"{len(over)} need more (left alone): "
                  + (", ".join(f"{cid} ({n or '> 100'})" for cid, n in over) or "none")
                  + (f"; {len(res.waiting)} wait for seeds already planned" if res.waiting else ""))
    console.print("The target is fixed from today's table, before the runs; the claims are read once their seeds are in "
                  "(adding seeds until an interval clears its bound would void the 95%).")
