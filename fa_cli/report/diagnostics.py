"""PPO's own diagnostics in ``fa report``: one figure per env, ``diagnostics_<env>``.

A row of panels per diagnostic (approximate KL, clip fraction, entropy loss,
explained variance, and where stored the extractor's, actor's and critic's gradient norms after
the clip with the global clip's factor, on a log scale) against steps, a column per observation setting (clean,
each noise of the noise grid), one line per condition: the mean over the condition's seeds at
each PPO update, with a t 95% band, the same seeds and the same
interval as the learning curves (:mod:`fa_cli.report.figures`). The values are the
``ppo`` metrics rows the worker stores (:mod:`fa_cli.records`).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.colors import to_hex, to_rgb
from sqlalchemy import select

from fa_cli import plots, records
from fa_cli.plots import ARCH_LABELS, CurveSeries
from fa_cli.db.engine import Store
from fa_cli.db.models import Metric
from fa_cli.report.estimators import align_curves, curve_band
from fa_cli.report.panels import noise_row, noise_row_title, ordered_noise_rows, preferred_stack

# SB3 logger key -> panel title
DIAGNOSTIC_KEYS = {
    "train/approx_kl": "approximate KL",
    "train/clip_fraction": "clip fraction",
    "train/entropy_loss": "entropy loss",
    "train/explained_variance": "explained variance",
}
# Per-module gradient norms after the clip, and the global clip's factor (fa_cli.training.callbacks.GradientNorms):
# a module starved by the clip shows as a row far below the others. Drawn on a log scale; rows with
# nothing stored (databases from before fa kept them) are left out.
GRADIENT_KEYS = {
    "grad/extractor_norm_clipped": "extractor's gradient norm, clipped",
    "grad/actor_norm_clipped": "actor's gradient norm, clipped",
    "grad/critic_norm_clipped": "critic's gradient norm, clipped",
    "grad/clip_factor": "global clip's scale factor",
}
MAX_POINTS = 200  # a curve with more updates is averaged over consecutive updates down to this many


def load_diagnostics(
    store: Store, job_ids: Iterable[int], keys: Sequence[str] = tuple(DIAGNOSTIC_KEYS)
) -> dict[int, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Per job, per key: (steps, values) of every PPO update, in step order (updates without the key left out)."""
    ids = sorted(set(job_ids))
    out: dict[int, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    if not ids:
        return out
    pairs: dict[int, dict[str, list[tuple[int, float]]]] = defaultdict(lambda: defaultdict(list))
    with store.read() as conn:
        for start in range(0, len(ids), 500):
            rows = conn.execute(
                select(Metric.job_id, Metric.data)
                .where(Metric.kind == records.PPO, Metric.job_id.in_(ids[start:start + 500]))
                .order_by(Metric.job_id, Metric.timestep, Metric.id)
            )
            for job_id, data in rows:
                for t, values in records.expand_ppo(data):
                    for key in keys:
                        if key in values:
                            pairs[job_id][key].append((int(t), float(values[key])))
    for job_id, by_key in pairs.items():
        out[job_id] = {
            key: (np.array([t for t, _ in p], dtype=float), np.array([v for _, v in p], dtype=float))
            for key, p in by_key.items() if p
        }
    return out


def _thin(grid: np.ndarray, matrix: np.ndarray, limit: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Average consecutive updates so a curve has at most ``limit`` points."""
    n = len(grid)
    if n <= limit:
        return grid, matrix
    edges = np.linspace(0, n, limit + 1).astype(int)
    return (np.array([grid[a:b].mean() for a, b in zip(edges[:-1], edges[1:])]),
            np.stack([matrix[:, a:b].mean(axis=1) for a, b in zip(edges[:-1], edges[1:])], axis=1))


def condition_curve(curves: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, ...] | None:
    """Seeds' curves of one key -> (steps, mean, low, high), as :class:`fa_cli.report.figures.CurveMaker` does."""
    aligned = align_curves(curves)
    if aligned is None:
        return None
    grid, matrix = _thin(*aligned)
    # The t interval of the mean over seeds at each update; one seed has no interval: no band.
    return (grid, *curve_band(matrix))


def _chosen(conditions: Sequence[Any]) -> dict[Any, Any]:
    """Per condition, the summary with the most finished seeds (then the biggest budget) that has seeds to show."""
    chosen: dict[Any, Any] = {}
    for c in conditions:
        if not c.used:
            continue
        best = chosen.get(c.condition)
        if best is None or (c.done, c.budget) > (best.done, best.budget):
            chosen[c.condition] = c
    return chosen


LATE_FRACTION = 0.8  # the late-training table reads the updates after this fraction of the budget


def write_late_table(store: Store, conditions: Sequence[Any], out_dir: Path) -> Path | None:
    """Write ``diagnostics.md``: per condition, the median of each diagnostic over the updates of its last
    20% of training (steps >= :data:`LATE_FRACTION` x budget), all its seeds' updates pooled; None if none stored."""
    chosen = _chosen(conditions)
    data = load_diagnostics(store, (r.job_id for c in chosen.values() for r in c.used))
    if not data:
        return None
    lines = [
        "# PPO's diagnostics late in training", "",
        f"Per condition: the median of each diagnostic over every PPO update after {LATE_FRACTION:.0%} of the "
        "budget, the updates of all its seeds pooled (the seeds of summary.md); `updates` counts them. The whole "
        "curves are in the diagnostics figures.", "",
        "| Condition | Seeds | Updates | " + " | ".join(DIAGNOSTIC_KEYS.values()) + " |",
        "|---|---:|---:|" + "---:|" * len(DIAGNOSTIC_KEYS),
    ]
    for c in chosen.values():
        cells, updates = [], 0
        for key in DIAGNOSTIC_KEYS:
            late = [v[t >= LATE_FRACTION * c.budget] for t, v in (data.get(r.job_id, {}).get(key, (np.array([]),) * 2)
                                                                    for r in c.used)]
            pooled = np.concatenate(late) if late else np.array([])
            updates = max(updates, len(pooled))
            cells.append(f"{np.median(pooled):.3f}" if len(pooled) else "n/a")
        label = c.condition.label.replace("|", "\\|")  # a Markdown table cell
        lines.append(f"| `{label}` | {len(c.used)} | {updates} | " + " | ".join(cells) + " |")
    path = out_dir / "diagnostics.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _columns(chosen: Sequence[Any]) -> tuple[dict[str, str], dict[str, list[Any]], int | None]:
    """One env's conditions by figure column: clean at the preferred stack, clean at other stacks, then a
    column per noise row of the noise grid (appended, then added to real features), at the preferred stack.

    :return: column -> title, column -> its conditions (in drawing order), the preferred stack
    """
    stack = preferred_stack(c.frame_stack for c in chosen)
    titles: dict[str, str] = {}
    members: dict[str, list[Any]] = defaultdict(list)
    for c in sorted(chosen, key=lambda c: c.condition.sort_key()):
        if c.noise_type == "none":
            column = "clean" if c.frame_stack == stack else "clean-stacks"
            titles.setdefault(column, f"clean (F={stack})" if column == "clean" else "clean, other frame stacks")
        elif c.frame_stack == stack:
            column = noise_row(c.noise_type, c.noise_mode)
            titles.setdefault(column, f"{noise_row_title(column)} (F={stack})")
        else:
            continue  # noise at another stack: in diagnostics.md, not in the figure
        members[column].append(c)
    order = [k for k in ("clean", "clean-stacks") if k in titles] + ordered_noise_rows(titles)
    return {k: titles[k] for k in order}, members, stack


def diagnostics_figures(store: Store, conditions: Sequence[Any], out_dir: Path, figures: dict, skipped: dict) -> None:
    """Draw ``diagnostics_<env>`` for every env with PPO diagnostics (the report's hook).

    A grid per env: a row per diagnostic, a column per observation setting (see :func:`_columns`), so
    that a panel holds a handful of lines: colour the arch, line style the noise width as in the noise
    grid; in the other frame stacks' column each condition has a colour of its own.

    :param conditions: :class:`fa_cli.report.stats.ConditionSummary` objects; per condition the
        group with the most finished seeds (then the biggest budget), its ``used`` seeds
    """
    chosen = _chosen(conditions)
    data = load_diagnostics(store, (r.job_id for c in chosen.values() for r in c.used),
                            (*DIAGNOSTIC_KEYS, *GRADIENT_KEYS))
    if not data:  # none stored (a database from before fa kept them, or nothing trained yet): no figure, no note
        return
    drawn = False
    for env in sorted({c.env_id for c in chosen.values()}):
        columns, members, stack = _columns([c for c in chosen.values() if c.env_id == env])
        panels: dict[tuple[str, str], list[CurveSeries]] = defaultdict(list)
        for column, group in members.items():
            # The other stacks' column: each condition a shade of its arch's colour (colour is the arch everywhere).
            shades = [_shade(plots.arch_colour(c.arch), x) for c, x in zip(group, np.linspace(-0.45, 0.45, len(group)))]
            for c, shade in zip(group, shades):
                own_colour = shade if column == "clean-stacks" else None
                label = (f"{ARCH_LABELS.get(c.arch, c.arch)}, F={c.frame_stack}" if column.startswith("clean")
                         else f"{ARCH_LABELS.get(c.arch, c.arch)}, {c.noise_dims} dims")
                for key in (*DIAGNOSTIC_KEYS, *GRADIENT_KEYS):
                    curves = [data[r.job_id][key] for r in c.used if key in data.get(r.job_id, {})]
                    made = condition_curve(curves)
                    if made is None:
                        continue
                    grid, mean, low, high = made
                    text = f"{label} (n={len(curves)}{', partial' if c.partial else ''})"
                    panels[(key, column)].append(CurveSeries(
                        label=text, arch=c.arch, timesteps=grid, mean=mean, low=low, high=high,
                        dims=0 if column.startswith("clean") else c.noise_dims, partial=c.partial, colour=own_colour))
        if panels:
            name = f"diagnostics_{plots.safe_name(env)}"
            stored = {key for key, _ in panels}
            titles = {**DIAGNOSTIC_KEYS, **{k: t for k, t in GRADIENT_KEYS.items() if k in stored}}
            figures[name] = plots.plot_diagnostics(env, panels, titles=titles, columns=columns, out_dir=out_dir,
                                                   name=name, log_rows=set(GRADIENT_KEYS))
            drawn = True
    if not drawn:
        skipped["diagnostics_<env>"] = "no condition's seeds share PPO diagnostics at common steps"


def _shade(colour: str, amount: float) -> str:
    """``colour`` lighter (``amount`` > 0, towards white) or darker (< 0, towards black): the same hue."""
    rgb = np.array(to_rgb(colour))
    target = np.ones(3) if amount > 0 else np.zeros(3)
    return to_hex(rgb + abs(amount) * (target - rgb))
