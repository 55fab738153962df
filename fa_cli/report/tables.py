"""The report's tables: ``summary.md``, ``summary.csv``, ``summary.json``, ``versus.md``, ``ranking.md``,
``index.md``, and the terminal summary's cells as text (:mod:`fa_cli.cli.display` renders them).

Everything here formats numbers :mod:`fa_cli.report.stats` computed and lists the figures
:mod:`fa_cli.report.figures` drew; nothing is computed or read from the database.
"""

from __future__ import annotations

import csv
import json
import math
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fa_cli.report import behaviour, claims
from fa_cli.report.data import SITTING_GAP_SECONDS, TRAIN_BINS
from fa_cli.report.estimators import CONFIDENCE, welch_interval
from fa_cli.report.stats import ANT_HIGH_RETURN, ANT_STILL_DISTANCE, ConditionSummary

if TYPE_CHECKING:
    from fa_cli.report import ReportResult


def _fmt(value: float | None, digits: int = 1) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"{value:,.{digits}f}"


def _fmt_ci(low: float, high: float, digits: int = 1) -> str:
    if math.isnan(low) or math.isnan(high):
        return "[n/a]"
    return f"[{low:,.{digits}f}, {high:,.{digits}f}]"


def _seeds_text(c: ConditionSummary) -> str:
    extra = [f"{n} {name}" for name, n in
             (("running", c.running), ("queued", c.queued), ("failed", c.failed), ("cancelled", c.cancelled)) if n]
    return f"{c.done}/{c.planned}" + (f" ({', '.join(extra)})" if extra else "")


def _behaviour_text(c: ConditionSummary) -> str:
    parts = []
    if "forward_distance" in c.behaviour:
        parts.append(f"dist {c.behaviour['forward_distance']:.2f} m")
    outcome = behaviour.outcome_text(c.outcomes, c.outcomes_derived)
    if outcome:
        parts.append(outcome)
    if "fuel" in c.behaviour:
        parts.append(f"fuel {c.behaviour['fuel']:.1f}")
    return ", ".join(parts)


def _flags_text(c: ConditionSummary) -> str:
    flags = []
    if c.partial:
        flags.append(f"partial (latest evals, step >= {c.final_timestep:,})")
    if not c.has_data:
        flags.append("no evals yet")
    if c.reward_without_locomotion:
        flags.append("reward without locomotion")
    if c.version_sets > 1:
        flags.append(f"mixed versions ({c.version_sets} sets)")
    if c.collapsed:
        flags.append("collapsed seed " + ", ".join(str(seed) for seed in sorted(c.collapsed)))
    return "; ".join(flags)


def _attention_text(c: ConditionSummary) -> str:
    parts = []
    if not math.isnan(c.real_to_noisy):
        parts.append(f"{c.real_to_noisy:.2f} {_fmt_ci(c.real_to_noisy_low, c.real_to_noisy_high, 2)}")
    if not math.isnan(c.noisy_to_noisy):
        parts.append(f"{c.noisy_to_noisy:.2f} {_fmt_ci(c.noisy_to_noisy_low, c.noisy_to_noisy_high, 2)}")
    text = " / ".join(parts)
    if text and not math.isnan(c.uniform_share):
        text += f" ({c.uniform_share:.2f})"
    if not math.isnan(c.attention_entropy):
        text += ("; " if text else "") + f"H {c.attention_entropy:.2f}"
    return text


def _p_text(c: ConditionSummary) -> str:
    if math.isnan(c.p_beats_mlp):
        return ""
    return f"{c.p_beats_mlp:.2f} {_fmt_ci(c.p_low, c.p_high, 2)}"


def _md_cell(text: str) -> str:
    # A pipe splits a Markdown table cell even inside a code span unless escaped.
    return text.replace("|", "\\|")


def _skipped_row_lines(result: ReportResult) -> list[str]:
    """The job rows the report left out, as fa cannot read them (as code: the text is the database's)."""
    if not result.skipped_rows:
        return []
    return ["Left out, as fa cannot read their rows:", "",
            *(f"- skipped `{name.replace('`', chr(39))}`" for name in result.skipped_rows), ""]


def write_tables(result: ReportResult, smoothing: int) -> list[Path]:
    """Write ``summary.md``, ``summary.csv`` and ``summary.json``; returns their paths."""
    out = result.out_dir
    rows = [c.row() for c in result.conditions]
    csv_path, json_path, md_path = out / "summary.csv", out / "summary.json", out / "summary.md"
    _write_csv(csv_path, rows)
    _write_summary_json(json_path, result, rows, smoothing)
    _write_summary_md(md_path, result)
    return [md_path, csv_path, json_path]


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    columns = list(dict.fromkeys(k for row in rows for k in row))
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in columns})


def _write_summary_json(path: Path, result: ReportResult, rows: list[dict[str, Any]], smoothing: int) -> None:
    payload = {
        "database": result.db,
        "metric": result.metric,
        "smoothing": smoothing,
        "status_counts": result.status_counts,
        "settings": settings(),
        "conditions": rows,
        "failed_jobs": result.failed_jobs,
        "figures": {name: [p.name for p in paths] for name, paths in result.figures.items()},
        "skipped_figures": result.skipped,
        "attention_job": result.attention_job,
        "provenance": result.provenance,
        "compute": compute_payload(result),
        "sittings": [sitting.row() for sitting in result.sittings],
    }
    path.write_text(json.dumps(payload, indent=2) + "\n")


def _write_summary_md(path: Path, result: ReportResult) -> None:
    lines = [
        "# Summary",
        "",
        f"Database `{result.db}`; jobs: " + ", ".join(f"{n} {s}" for s, n in result.status_counts.items()) + ".",
        "",
        "Final = eval return at each seed's last evaluation, mean ± sample std over the seeds used; "
        "Final per seed = seed:final of each seed used. "
        "Mean [95% CI] = the mean final over the seeds with its Student t 95% interval (n - 1 degrees of "
        "freedom; it holds its level at any n for normal seeds, where a bootstrap over 3 seeds is their min-max). "
        "IQM = rliable interquartile mean (no interval: none holds its level at a handful of seeds; at 3 seeds "
        "it is the mean). AUC = mean eval return over training (trapezoid area / span "
        "of eval points). P(>mlp) = rliable probability that a seed of this arch beats a PPO-MLP seed "
        "in the same env, stack, noise and budget. Seeds = finished / planned; statistics use finished "
        "seeds only, or, marked partial, the latest eval of unfinished ones when none has finished. "
        f"Reward without locomotion = Ant mean return > {ANT_HIGH_RETURN:g} with mean forward distance "
        f"< {ANT_STILL_DISTANCE:g} m. Attention (attention archs with noise, final eval, mean over seeds "
        "[95% CI]): the attention mass a real-feature query puts on noisy keys, and a noisy query puts on "
        "noisy keys, against k/d, the share a uniform row would give; H = mean entropy of an attention row "
        "in nats. Mixed versions = the seeds used ran on different Python/torch/SB3/gymnasium/pybullet/numpy "
        "versions (see index.md).",
        "",
        "| Condition | Budget | Seeds | Final (mean ± std) | Final per seed | Mean [95% CI] | IQM | AUC | P(>mlp) [95% CI] "
        "| Behaviour | Attention real→noisy / noisy→noisy (k/d) | Flags |",
        "|---|---:|---|---:|---|---|---:|---:|---|---|---|---|",
    ]
    for c in result.conditions:
        final = f"{_fmt(c.final_mean)} ± {_fmt(c.final_std)}" if c.has_data else "n/a"
        mean_text = f"{_fmt(c.final_mean)} {_fmt_ci(c.final_low, c.final_high)}" if c.has_data else "n/a"
        lines.append(
            f"| `{_md_cell(c.condition.label)}` | {c.budget:,} | {_seeds_text(c)} | {final} | {c.finals_by_seed()} "
            f"| {mean_text} | {_fmt(c.iqm)} | {_fmt(c.auc_mean)} "
            f"| {_p_text(c)} | {_behaviour_text(c)} | {_attention_text(c)} | {_flags_text(c)} |"
        )
    if result.failed_jobs:
        lines += ["", "## Failed jobs", "", "| Job | Condition | Seed | Last error line |", "|---:|---|---:|---|"]
        for f in result.failed_jobs:
            lines.append(f"| {f['job_id']} | `{_md_cell(f['condition'])}` | {f['seed']} | {_md_cell(f['error'])} |")
    path.write_text("\n".join(lines) + "\n")


def write_versus(result: ReportResult) -> Path | None:
    """Write ``versus.md``: each architecture against PPO-MLP in the same env, stack, noise and budget,
    where both have finished seeds; None when no such pair exists."""
    pairs = [c for c in result.conditions if c.mlp is not None and not c.partial and not c.mlp.partial]
    if not pairs:
        return None
    lines = [
        "# Head to head: each architecture against PPO-MLP",
        "",
        "Per setting (env, frame stack, noise, budget) where PPO-MLP and another architecture both have finished "
        "seeds. Final = eval return at each seed's last evaluation, mean ± sample std. Difference = mean minus "
        f"PPO-MLP's mean with its Welch {CONFIDENCE:.0%} interval; P(> PPO) = the probability that a seed of the "
        "architecture beats a seed of PPO-MLP, with a score interval that stays honest at three seeds a side "
        "(3 x 3 pairs all agreeing gives [0.50, 1.00], not [1, 1]). No verdicts here: claims.md applies stated rules.",
        "",
        "| Setting | Budget | Arch | Seeds (arch / PPO) | PPO-MLP final | Final | Difference [95% CI] "
        "| P(> PPO) [95% CI] | Behaviour (PPO-MLP / arch) | Attention real→noisy (k/d) |",
        "|---|---:|---|---|---:|---:|---|---|---|---|",
    ]
    for c in pairs:
        mlp = c.mlp
        attention = (f"{c.real_to_noisy:.2f} ({c.uniform_share:.2f})"
                     if c.noise_type != "none" and not (math.isnan(c.real_to_noisy) or math.isnan(c.uniform_share))
                     else "")
        lines.append(
            f"| `{_md_cell(c.setting_label)}` | {c.budget:,} | {c.arch} | {c.n_used} / {mlp.n_used} "
            f"| {_fmt(mlp.final_mean)} ± {_fmt(mlp.final_std)} | {_fmt(c.final_mean)} ± {_fmt(c.final_std)} "
            f"| {_fmt(c.diff_mlp)} {_fmt_ci(c.diff_mlp_low, c.diff_mlp_high)} | {_p_text(c)} "
            f"| {_behaviour_text(mlp) or '-'} / {_behaviour_text(c) or '-'} | {attention} |"
        )
    path = result.out_dir / "versus.md"
    path.write_text("\n".join(lines) + "\n")
    return path


# The ranking's settings: where at least this many architectures have finished seeds (an ablation, not a pair).
RANKING_MIN_ARCHS = 3


def ranking(result: ReportResult) -> list[tuple[ConditionSummary, ...]]:
    """The settings (env, stack, noise, budget) where :data:`RANKING_MIN_ARCHS` or more architectures have
    finished seeds, each as its conditions ordered by mean final eval return, best first, in report order."""
    settings: dict[tuple, list[ConditionSummary]] = {}
    for c in result.conditions:
        if c.has_data and not c.partial:
            settings.setdefault(c.setting_key(), []).append(c)
    return [tuple(sorted(members, key=lambda c: (-c.final_mean, c.arch)))
            for members in settings.values() if len(members) >= RANKING_MIN_ARCHS]


def _order_text(ranked: tuple[ConditionSummary, ...], steps: list[tuple[float, float, float]]) -> str:
    """``a > b ≈ c``: ">" where the Welch interval of a step (:func:`fa_cli.report.estimators.welch_interval` of two
    neighbours) lies above 0, "≈" where it reaches 0 or cannot be formed (a single seed)."""
    text = ranked[0].arch
    for (_, low, _), below in zip(steps, ranked[1:]):
        text += (" > " if low > 0 else " ≈ ") + below.arch
    return text


def write_ranking(result: ReportResult) -> Path | None:
    """Write ``ranking.md``: in each setting with three or more architectures, the architectures in order
    of their mean final return, each against the next, and their mean rank over the settings of an env and
    budget that have them all; None when no setting has three."""
    settings = ranking(result)
    if not settings:
        return None
    lines = [
        "# The architectures ranked",
        "",
        f"Per setting (env, frame stack, noise, budget) where {RANKING_MIN_ARCHS} or more architectures have "
        "finished seeds: the architectures in order of their mean final eval return, best first. Each row's "
        f"difference is its mean minus the next row's, with the Welch {CONFIDENCE:.0%} interval; in the order "
        "line, \">\" marks a step whose interval lies above 0 (the seeds tell the two apart), \"≈\" one whose "
        "interval reaches 0 (they do not, or a single seed cannot say). Only neighbours are compared; "
        "claims.md tests the pairs a claim names.",
    ]
    groups: dict[tuple, list[tuple[ConditionSummary, ...]]] = {}
    for ranked in settings:
        steps = [welch_interval(above.finals, below.finals) for above, below in zip(ranked, ranked[1:])]
        lines += ["", f"## `{_md_cell(ranked[0].setting_label)}` at {ranked[0].budget:,} steps", "", f"Order: {_order_text(ranked, steps)}", "",
                  "| Rank | Arch | Seeds | Final (mean ± std) | Final per seed | Mean [95% CI] | Minus the next [95% CI] |",
                  "|---:|---|---|---:|---|---|---|"]
        for rank, c in enumerate(ranked, 1):
            step = f"{_fmt(steps[rank - 1][0])} {_fmt_ci(*steps[rank - 1][1:])}" if rank < len(ranked) else ""
            lines.append(f"| {rank} | {c.arch} | {_seeds_text(c)} | {_fmt(c.final_mean)} ± {_fmt(c.final_std)} "
                         f"| {c.finals_by_seed()} | {_fmt(c.final_mean)} {_fmt_ci(c.final_low, c.final_high)} | {step} |")
        groups.setdefault((ranked[0].env_id, ranked[0].budget), []).append(ranked)
    lines += ["", "## Mean rank", "",
              "Per env and budget, each architecture's rank in every ranked setting (of how many), and its mean "
              "rank over the settings that rank every one of these architectures.", "",
              "| Env | Budget | Arch | Ranks (setting: rank of n) | Mean rank |", "|---|---:|---|---|---:|"]
    for (env_id, budget), members in groups.items():
        archs = sorted({c.arch for ranked in members for c in ranked})
        positions = [{c.arch: i for i, c in enumerate(ranked, 1)} for ranked in members]  # arch -> rank, per setting
        rows = []
        for arch in archs:
            listed = ", ".join(f"F{ranked[0].frame_stack} {ranked[0].noise_label}: {place[arch]} of {len(ranked)}"
                               for ranked, place in zip(members, positions) if arch in place)
            complete = [place[arch] for place in positions if len(place) == len(archs)]
            rows.append((sum(complete) / len(complete) if complete else math.nan, arch, listed))
        for mean_rank, arch, ranks in sorted(rows, key=lambda row: (math.isnan(row[0]), row[0], row[1])):
            lines.append(f"| {env_id} | {budget:,} | {arch} | {ranks} | {_fmt(mean_rank, 2)} |")
    path = result.out_dir / "ranking.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def compute_payload(result: ReportResult) -> dict[str, Any]:
    """What the jobs cost, for ``summary.json``: per env and arch, and in all."""
    return {
        "groups": [g.row() for g in result.compute],
        "worker_hours": round(sum(g.worker_seconds for g in result.compute) / 3600.0, 4),
        "busy_wall_hours": round(result.busy_seconds / 3600.0, 4),
        "planned_hours": round(sum(g.planned_hours for g in result.compute), 4),
        "projected_hours": round(sum(g.projected_hours for g in result.compute), 4),
    }


def _compute_lines(result: ReportResult) -> list[str]:
    """``index.md``'s "What it cost": worker-hours per env and arch against the plan's estimate."""
    lines = [
        "", "## What it cost", "",
        "Worker-hours: the ended attempts' time from claim to end, one worker each (start-up, evaluation and "
        "checkpoints count; released attempts too, and a lost one until its job's last heartbeat). "
        "Plan = what `fa plan` estimates for the whole group at its plan-time rates (steps/s per env in "
        "fa_cli/presets.py over the arch's cost at each job's tokens a frame, fa_cli/architectures.py); "
        "steps/s plan is their mean over the group's jobs. "
        "Projection = worker-hours spent plus the steps left, each job's at the rate of its env, arch and noise "
        "width, as `fa status` takes them for the ETA; * = some of them have no measured rate yet: their plan-time "
        "rate, scaled by how fast the arch's measured widths (else all) ran against their plan.",
        "",
        "| Env | Arch | Jobs done / planned | Attempts | Worker-hours | Steps/s measured | Steps/s plan "
        "| Plan h | Projection h |",
        "|---|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    for g in result.compute:
        attempts = ", ".join(f"{n} {outcome}" for outcome, n in sorted(g.attempts.items(), key=lambda kv: -kv[1])) or "none"
        star = "*" if g.estimated else ""
        lines.append(
            f"| {g.env_id} | {g.arch} | {g.done} / {g.jobs} | {attempts} | {g.worker_seconds / 3600:.2f} "
            f"| {_fmt(g.measured_rate, 0)} | {g.planned_rate:.0f} | {g.planned_hours:.2f} "
            f"| {g.projected_hours:.2f}{star} |"
        )
    total = compute_payload(result)
    lines.append(
        f"| **all** | | {sum(g.done for g in result.compute)} / {sum(g.jobs for g in result.compute)} | "
        f"{sum(sum(g.attempts.values()) for g in result.compute)} | {total['worker_hours']:.2f} | | "
        f"| {total['planned_hours']:.2f} | {total['projected_hours']:.2f} |"
    )
    lines += ["", f"Busy wall time (at least one attempt running): {result.busy_seconds / 3600:.2f} h."]
    return lines


def _utc(epoch: float | None) -> str:
    return "running" if epoch is None else datetime.fromtimestamp(epoch, timezone.utc).strftime("%Y-%m-%d %H:%M")


def _job_steps(pairs: list[tuple[int, int]], word: str) -> str:
    return "; ".join(f"{job} {word} {step:,}" for job, step in pairs) or "-"


def _sitting_lines(result: ReportResult) -> list[str]:
    """``index.md``'s "Sittings": each stretch of the run between stops, and what each stop left behind."""
    lines = [
        "", "## Sittings", "",
        "A sitting: one start of `fa work` (or several side by side) to its stop, read from the attempts: a new "
        f"one begins with an attempt claimed while nothing ran, {SITTING_GAP_SECONDS:.0f} s or more after the last "
        "attempt ended or right after a stop. A stop (Ctrl-C, SIGTERM) releases each running job with a checkpoint "
        "at its last rollout start, so it loses at most one rollout of steps per released job and the workers' "
        "start-up; the next sitting resumes those jobs from their checkpoints. An attempt whose worker died is "
        "lost: the claim that takes its job over ends it at the job's last heartbeat, so it counts the time its "
        "worker ran. Busy h: wall time with an ended attempt running; worker-h: the ended "
        "attempts' time summed; pace: the time those attempts would have taken at the whole run's rates (each "
        "one's steps at the steps/s of its env, arch and noise width over all finished attempts) over the time "
        "they took, so 0.50x trained half as fast as the run on the whole (another machine, more load, or slower code).",
        "",
        "| # | Started (UTC) | Ended (UTC) | Busy h | Worker-h | Pace | Attempts | Resumed (job from step) "
        "| Released (job at step) | fa commit | Host (CPU) |",
        "|---:|---|---|---:|---:|---:|---|---|---|---|---|",
    ]
    for sitting in result.sittings:
        attempts = ", ".join(f"{n} {outcome}" for outcome, n in sitting.outcomes.items())
        lines.append(
            f"| {sitting.number} | {_utc(sitting.started_at)} | {_utc(sitting.ended_at)} "
            f"| {sitting.busy_seconds / 3600:.2f} | {sitting.worker_seconds / 3600:.2f} "
            f"| {'-' if sitting.pace is None else f'{sitting.pace:.2f}x'} | {attempts} "
            f"| {_job_steps(sitting.resumed, 'from')} | {_job_steps(sitting.released, 'at')} "
            f"| {_md_cell(', '.join(sitting.commits))} | {_md_cell(', '.join(sitting.hosts))} |"
        )
    return lines


def settings() -> dict[str, Any]:
    """The statistics' settings, as ``summary.json`` records them."""
    return {
        "confidence": CONFIDENCE,
        "interval": "Student t for the mean over seeds (scipy.stats.t, n - 1 df); differences: Welch",
        "ant_high_return": ANT_HIGH_RETURN,
        "ant_still_distance_m": ANT_STILL_DISTANCE,
        "train_bins": TRAIN_BINS,
        "std": "sample (ddof=1)",
        "auc": "trapezoid over eval points / span of eval points",
    }


_FIGURE_NOTES = {
    "diagnostics": "PPO's approximate KL, clip fraction, entropy loss and explained variance at every update "
                   "(rows) per observation setting (columns: clean, other stacks, each noise of the noise grid), one line "
                   "per condition, mean over seeds with a t 95% band (fa_cli/report/diagnostics.py)",
    "clean": "learning curves on clean observations, PPO-MLP (red) against Frame Attention (blue), "
             "mean over seeds with a t 95% band (paper Figs 2-3)",
    "noise_grid": "learning curves under observation noise: rows ramp / uniform / gaussian on appended dims, "
                  "each followed, where such runs exist, by the same noise added to the real features (corrupt mode, "
                  "e.g. the additive ramp), columns env, "
                  "orange PPO-MLP, purple Frame Attention, line style = number of noisy dims (paper Fig 4)",
    "stack_sweep": "final eval return against frame stack on clean observations, mean with t 95% CI",
    "ablation": "final eval return per architecture and noise condition, mean with t 95% CI",
    "robustness": "final eval return against the number of noisy dims, a panel per env and noise (appended, or "
                  "added to real features), a line per architecture with t 95% CIs, dashed: each "
                  "architecture's final return on clean observations at the same stack",
    "attention": "the job's mean attention matrix at its last eval (noisy features marked red on both axes), "
                 "the attention mass real-feature queries and noisy queries put on noisy keys over training "
                 "against the uniform share k/d, and the entropy of attention rows against its maximum ln d",
}


def _figure_note(name: str) -> str:
    return _FIGURE_NOTES.get(name.split("_")[0] if name.startswith(("clean_", "attention_", "diagnostics_")) else name, "")


def write_index(result: ReportResult, smoothing: int) -> None:
    """Write ``index.md``: every figure and table with a line on what it shows, and what trained the jobs."""
    curves = "eval returns" if result.metric == "eval" else f"training episode returns ({TRAIN_BINS} bins per run)"
    if smoothing > 1:
        curves += f", moving average of {smoothing} points"
    jobs = ", ".join(f"{n} {s}" for s, n in result.status_counts.items())
    lines = ["# fa report", "", f"Database `{result.db}`. Learning curves show {curves}. Jobs: {jobs}.", "",
             *_skipped_row_lines(result), "## Figures", ""]
    for name, paths in result.figures.items():
        links = " · ".join(f"[{p.suffix[1:].upper()}]({p.name})" for p in paths)
        lines.append(f"- **{name}** ({links}): {_figure_note(name)}.")
    if result.skipped:
        lines += ["", "Not drawn:", ""]
        lines += [f"- **{name}**: {why}." for name, why in result.skipped.items()]
    lines += [
        "",
        "## Tables",
        "",
        "- [summary.md](summary.md): per condition, seeds finished / planned with running, queued, failed and "
        "cancelled counts, final return, IQM, AUC, P(beats PPO-MLP), behaviour and flags.",
        "- [summary.csv](summary.csv): the same, one row per condition and budget, for spreadsheets.",
        "- [summary.json](summary.json): the same plus settings, failed jobs' errors and the figure list.",
    ]
    if any(p.name == "versus.md" for p in result.tables):
        lines.append("- [versus.md](versus.md): each architecture against PPO-MLP in the same setting: both finals, "
                     "the difference with its 95% interval, P(beats PPO-MLP), behaviour and attention side by side.")
    if any(p.name == "ranking.md" for p in result.tables):
        lines.append("- [ranking.md](ranking.md): where three or more architectures ran the same setting (the "
                     "ablation), their order by final return, each against the next, and their mean rank.")
    if any(p.name == "controls.md" for p in result.tables):
        lines.append("- [controls.md](controls.md): each control (a labelled departure from the paper's setup) against the "
                     "paper's condition: the attention arch's effect over PPO-MLP with and without it, and what it changed "
                     "for each arch, with 95% intervals.")
    if any(p.name == "diagnostics.md" for p in result.tables):
        lines.append("- [diagnostics.md](diagnostics.md): per condition, PPO's approximate KL, clip fraction, entropy "
                     "loss and explained variance late in training (medians over the updates of the last 20% of the budget).")
    if result.claims:
        t = claims.tally(result.claims)
        lines.append("- [claims.md](claims.md): the paper's claims evaluated on this database (headline, Holm-adjusted, "
                     "endpoint-sensitive claims left out: " + ", ".join(f"{n} {v}" for v, n in t["headline"].items())
                     + f"; {t['endpoint_sensitive']} endpoint-sensitive, {t['not_testable']} not testable, pooled claims "
                     "apart); claims.json for programs.")
    if result.provenance:
        lines += ["", "## What trained these jobs", "",
                  "| Attempts | fa (commit) | Python | torch | SB3 | gymnasium | pybullet | numpy | Host | CPU |",
                  "|---:|---|---|---|---|---|---|---|---|---|"]
        for entry in result.provenance:
            packages = entry.get("packages") or {}
            commit = (entry.get("git_commit") or "")[:10] + ("+changes" if entry.get("git_dirty") else "")
            cells = [str(entry["attempts"]), f"{entry.get('fa')} ({commit or 'no checkout'})", entry.get("python")]
            cells += [packages.get(k) for k in ("torch", "stable-baselines3", "gymnasium", "pybullet", "numpy")]
            cells += [entry.get("host"), entry.get("cpu")]
            lines.append("| " + " | ".join(_md_cell(str(c or "?")) for c in cells) + " |")
    if result.compute:
        lines += _compute_lines(result)
    if result.sittings:
        lines += _sitting_lines(result)
    result.index.write_text("\n".join(lines) + "\n")


# --- terminal: cells for fa_cli.cli.display ---------------------------------------------------


def condition_cells(result: ReportResult) -> list[dict[str, Any]]:
    """The terminal summary's cells, as text: one dict per condition (``fa report``'s display renders them).

    Keys: ``condition`` (the typed :class:`~fa_cli.report.data.Condition`), ``budget`` (shown where one
    condition has several), ``seeds``, ``final`` (mean ± std), ``ci`` (the 95% interval), ``auc``,
    ``p`` and ``p_ci`` (P(>mlp)), ``behaviour``, ``flags``, ``partial`` and ``has_data``.
    """
    several = Counter(c.condition for c in result.conditions)
    cells = []
    for c in result.conditions:
        cells.append({
            "condition": c.condition, "budget": c.budget if several[c.condition] > 1 else None,
            "seeds": _seeds_text(c), "done": f"{c.done}/{c.planned}",
            "final": f"{_fmt(c.final_mean)} ± {_fmt(c.final_std)}" if c.has_data else "n/a",
            "ci": _fmt_ci(c.final_low, c.final_high) if c.has_data else "n/a",
            "auc": _fmt(c.auc_mean),
            "p": "" if math.isnan(c.p_beats_mlp) else f"{c.p_beats_mlp:.2f}",
            "p_ci": "" if math.isnan(c.p_beats_mlp) else _fmt_ci(c.p_low, c.p_high, 2),
            "behaviour": _behaviour_text(c), "flags": _flags_text(c), "partial": c.partial, "has_data": c.has_data,
        })
    return cells


def claim_cells(result: ReportResult) -> list[dict[str, Any]]:
    """The testable claims' cells, as text: ``id``, ``effect``, ``p``, ``verdict``, ``sensitive``, ``holm``, ``needed``."""
    cells = []
    for r in result.claims:
        if r.verdict == "not testable":
            continue
        digits = 3 if r.claim.test in ("attention_below_uniform", "overhead") else 1
        cells.append({
            "id": r.claim.id, "effect": f"{_fmt(r.effect, digits)} {_fmt_ci(r.low, r.high, digits)}",
            "p": "" if math.isnan(r.p_better) else f"{r.p_better:.2f} {_fmt_ci(r.p_low, r.p_high, 2)}",
            "verdict": r.verdict, "sensitive": r.sensitive, "holm": r.adjusted,
            "needed": str(r.seeds_needed or "") if r.verdict == "inconclusive" else "",
        })
    return cells


def claims_lines(result: ReportResult) -> list[str]:
    """The lines under the claims: the headline tally and how many claims could not be tested."""
    t = claims.tally(result.claims)
    lines = ["headline (Holm, endpoint-sensitive left out): " + ", ".join(f"{n} {v}" for v, n in t["headline"].items())
             + f"; {t['endpoint_sensitive']} endpoint-sensitive; pooled apart"]
    untestable = sum(r.verdict == "not testable" for r in result.claims)
    if untestable:
        lines.append(f"{untestable} claim(s) compare conditions this database never ran: not testable (see claims.md)")
    return lines


def cost_line(result: ReportResult) -> str:
    """One line: worker-hours spent, busy wall time, and the whole queue's plan estimate against the projection."""
    total = compute_payload(result)
    return (f"cost: {total['worker_hours']:.2f} worker-hours in {total['busy_wall_hours']:.2f} h of busy wall time; "
            f"the plan estimated {total['planned_hours']:.2f} worker-hours for all {sum(g.jobs for g in result.compute)} "
            f"jobs, projection from the measured rates {total['projected_hours']:.2f} (index.md, What it cost)")
