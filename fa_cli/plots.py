"""Figures of a report, drawn from numbers :mod:`fa_cli.report` has already computed.

Nothing here reads the database or computes a statistic: every function takes
curves or points with their confidence bounds and writes one figure as PNG and
SVG. Figures are built on :class:`matplotlib.figure.Figure` with the Agg canvas
directly, never through ``pyplot``, so no global figure registry fills up and
nothing needs closing; a report is safe to build from a worker or a test.

Colours follow the paper: on clean observations (Figs 2-3) PPO is red and Frame
Attention blue; under noise (Fig 4) PPO is orange and Frame Attention purple,
with the number of noisy dimensions shown by the line style.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Mapping, Sequence
from typing import Any
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib import rc_context
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PatchCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle
from matplotlib.ticker import MaxNLocator

# One palette, one meaning per colour, in every figure: an arch's colour comes from its registry
# (ARCH_COLOURS: PPO orange, Frame Attention purple, ...), on clean and noisy observations alike;
# the colours below mean one other thing each and are none of the archs'; gray is for references
# (bands, uniform shares, "no runs"). ARCH_LABELS name the archs in legends.
from fa_cli.architectures import ARCH_COLOURS, ARCH_LABELS
from fa_cli.untrusted import safe_name  # noqa: F401  (figure names: plots.safe_name, as before)

# Fig 4: a line style and a marker per width (10, 20, 40, 100 noisy dimensions), so that two
# widths never differ by dash pattern alone: dotted with circles, long dashes with squares,
# dash-dot with triangles, solid without markers.
WIDTH_STYLES: dict[int, str | tuple[int, tuple[int, ...]]] = {10: ":", 20: (0, (7, 3)), 40: (0, (4, 2, 1, 2)), 100: "-"}
WIDTH_MARKERS: dict[int, str] = {10: "o", 20: "s", 40: "^", 100: ""}
_EXTRA_STYLES: list[tuple[int, tuple[int, ...]]] = [
    (0, (5, 1, 1, 1, 1, 1)), (0, (8, 2)), (0, (1, 3)), (0, (3, 1, 3, 3)),
]
_FALLBACK_COLOURS = ["tab:olive", "black"]  # an arch missing from the registry: none of the colours below
ENV_TITLES = {"AntBulletEnv-v0": "AntBullet", "LunarLanderContinuous-v3": "LunarLanderContinuous"}

PNG_DPI = 120


@dataclass(frozen=True)
class CurveSeries:
    """One aggregated learning curve: the mean over seeds and its 95% band.

    :param label: legend text
    :param arch: architecture (chooses the colour)
    :param timesteps: x values
    :param mean: mean over seeds at each timestep
    :param low: lower bound of the 95% interval (equal to ``mean`` for one seed)
    :param high: upper bound of the 95% interval
    :param dims: noisy dimensions (chooses the line style in the noise grid)
    :param partial: built from unfinished runs (drawn thinner, marked in the legend)
    :param colour: a colour of its own, where the arch's would not tell lines apart (None: the arch's)
    """

    label: str
    arch: str
    timesteps: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    dims: int = 0
    partial: bool = False
    colour: str | None = None


@dataclass(frozen=True)
class PointSeries:
    """Final returns of one architecture at several x positions (stacks or noise conditions).

    :param arch: architecture (chooses the colour)
    :param x: frame stacks (numbers) or condition labels (strings), one per point
    :param mean: mean final return per point
    :param low: lower 95% bound per point (NaN when there is a single seed)
    :param high: upper 95% bound per point
    :param partial: per point, whether it comes from unfinished runs (drawn hollow)
    """

    arch: str
    x: Sequence[float | str]
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    partial: Sequence[bool]


def arch_colour(arch: str, palette: Mapping[str, str] = ARCH_COLOURS) -> str:
    """The colour of ``arch`` in ``palette``, or a stable fallback for an arch it lacks."""
    if arch in palette:
        return palette[arch]
    return _FALLBACK_COLOURS[sum(map(ord, arch)) % len(_FALLBACK_COLOURS)]


def width_style(dims: int) -> str | tuple[int, tuple[int, ...]]:
    """The line style for ``dims`` noisy dimensions (Fig 4's styles, then extra dash patterns)."""
    return WIDTH_STYLES.get(dims, _EXTRA_STYLES[dims % len(_EXTRA_STYLES)])


def width_marker(dims: int) -> str:
    """The marker for ``dims`` noisy dimensions (none for a width without one)."""
    return WIDTH_MARKERS.get(dims, "D" if dims not in WIDTH_STYLES else "")


def _mean_limits(axes_series: Sequence[Sequence[CurveSeries]], pad: float = 0.08) -> tuple[float, float] | None:
    """Y limits that hold every curve's mean with a margin: bands wider than that are clipped at the
    axes, so that one wide band (3 seeds that disagree) does not squeeze every line into a strip."""
    means = [np.asarray(s.mean, dtype=float) for group in axes_series for s in group if len(s.mean)]
    if not means:
        return None
    values = np.concatenate(means)
    values = values[np.isfinite(values)]
    if not len(values):
        return None
    low, high = float(values.min()), float(values.max())
    span = (high - low) or 1.0
    return low - pad * span, high + pad * span


def env_title(env_id: str) -> str:
    return ENV_TITLES.get(env_id, env_id)


NOISE_COLOUR = "tab:red"  # noise: the noisy features' strips, the noisy queries' attention
REAL_COLOUR = "tab:blue"  # the real features' queries
ENTROPY_COLOUR = "tab:pink"  # attention rows' entropy
ATTENTION_GROUP_COLOURS = {"real_to_noisy": REAL_COLOUR, "noisy_to_noisy": NOISE_COLOUR, "all_to_noisy": "tab:gray"}


def save(fig: Figure, out_dir: Path, name: str) -> list[Path]:
    """Write ``fig`` as ``<name>.png`` and ``<name>.svg`` in ``out_dir``.

    :returns: the two paths, PNG first
    """
    FigureCanvasAgg(fig)
    png, svg = out_dir / f"{name}.png", out_dir / f"{name}.svg"
    fig.savefig(png, dpi=PNG_DPI)
    # The layout just computed for the PNG holds for the SVG too (it is in figure
    # fractions); freezing it skips a second constrained-layout pass, the costliest step.
    fig.set_layout_engine("none")
    # No date in the SVG and its element ids salted by the figure's name, not drawn at random:
    # re-running a report on the same data gives the same file.
    with rc_context({"svg.hashsalt": name}):
        fig.savefig(svg, metadata={"Date": None})
    return [png, svg]


def _draw_curve(ax, series: CurveSeries, colour: str, linestyle="-", band_alpha: float = 0.2, marker: str = "") -> None:
    # Curves of unfinished seeds are thinner and fainter, so they do not read as results.
    width, alpha = (1.1, 0.6) if series.partial else (1.8, 1.0)
    ax.plot(series.timesteps, series.mean, color=colour, linestyle=linestyle, linewidth=width, alpha=alpha,
            label=series.label, marker=marker or None, markersize=4, markevery=max(1, len(series.mean) // 6))
    if np.any(series.high > series.low):
        ax.fill_between(series.timesteps, series.low, series.high, color=colour, alpha=band_alpha, linewidth=0)


def plot_clean(env_id: str, series: Sequence[CurveSeries], *, ylabel: str, out_dir: Path, name: str) -> list[Path]:
    """Paper Figs 2-3: PPO against Frame Attention on clean observations in one env, written as PNG and SVG.

    :param env_id: the env (title)
    :param series: one curve per architecture
    :param ylabel: what the y axis measures (eval or training return, smoothing)
    :param out_dir: where to write
    :param name: file name without extension
    """
    return save(clean_figure(env_id, series, ylabel=ylabel), out_dir, name)


def clean_figure(env_id: str, series: Sequence[CurveSeries], *, ylabel: str) -> Figure:
    """The figure :func:`plot_clean` writes: each arch in its colour, as in every other figure."""
    fig = Figure(figsize=(6.4, 4.2), layout="constrained")
    ax = fig.add_subplot()
    for s in series:
        _draw_curve(ax, s, arch_colour(s.arch))
    ax.set_title(f"{env_title(env_id)}: clean observations")
    ax.set_xlabel("timesteps")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return fig


def plot_noise_grid(
    panels: dict[tuple[str, str], Sequence[CurveSeries]],
    noise_types: Sequence[str],
    envs: Sequence[str],
    *,
    stacks: dict[str, int],
    ylabel: str,
    out_dir: Path,
    name: str = "noise_grid",
    row_titles: Mapping[str, str] | None = None,
) -> list[Path]:
    """Paper Fig 4: rows are noise types, columns envs; colour is the arch, line style the width.

    :param panels: ``(row, env_id)`` -> the curves of that panel (may be missing)
    :param noise_types: row order (the rows' keys: noise types, or other names given a title)
    :param envs: column order
    :param stacks: the frame stack shown per env (titles)
    :param ylabel: what the y axis measures
    :param out_dir: where to write
    :param name: file name without extension
    :param row_titles: row -> how panel titles name it (default: "<row> noise")
    """
    return save(noise_grid_figure(panels, noise_types, envs, stacks=stacks, ylabel=ylabel, row_titles=row_titles),
                out_dir, name)


def noise_grid_figure(panels: dict[tuple[str, str], Sequence[CurveSeries]], noise_types: Sequence[str],
                      envs: Sequence[str], *, stacks: dict[str, int], ylabel: str,
                      row_titles: Mapping[str, str] | None = None) -> Figure:
    """The figure :func:`plot_noise_grid` writes."""
    rows, cols = len(noise_types), len(envs)
    fig = Figure(figsize=(5.6 * cols, 3.2 * rows + 1.2), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False, sharex="col", sharey="col")
    archs: dict[str, None] = {}
    widths: set[int] = set()
    any_partial = False
    for i, noise in enumerate(noise_types):
        for j, env in enumerate(envs):
            ax = axes[i][j]
            for s in panels.get((noise, env), ()):
                _draw_curve(ax, s, arch_colour(s.arch), width_style(s.dims), band_alpha=0.12, marker=width_marker(s.dims))
                archs[s.arch] = None
                widths.add(s.dims)
                any_partial |= s.partial
            if not panels.get((noise, env)):
                ax.text(0.5, 0.5, "no runs", ha="center", va="center", transform=ax.transAxes, color="gray")
            title = (row_titles or {}).get(noise, f"{noise} noise")
            # Two lines: the env, then the noise; one line is clipped at a column's width.
            ax.set_title(f"{env_title(env)} (F={stacks.get(env, '?')})\n{title}", fontsize="medium")
            ax.grid(alpha=0.3)
            if i == rows - 1:
                ax.set_xlabel("timesteps")
            if j == 0:
                ax.set_ylabel(ylabel)
    for j, env in enumerate(envs):  # each column's y range from its means (bands clipped at the axes)
        limits = _mean_limits([panels.get((noise, env), ()) for noise in noise_types])
        if limits is not None:
            axes[0][j].set_ylim(*limits)
    # One legend for the whole grid: colours name the archs, line styles and markers the widths.
    handles = [Patch(color=arch_colour(a), label=ARCH_LABELS.get(a, a)) for a in archs]
    handles += [Line2D([], [], color="black", linestyle=width_style(w), marker=width_marker(w) or None, markersize=4,
                       label=f"{w} noisy dims") for w in sorted(widths)]
    handles.append(Patch(color="gray", alpha=0.25, label="band: t 95% CI of the mean (clipped)"))
    if any_partial:
        handles.append(Line2D([], [], color="gray", linewidth=1.1, alpha=0.6, label="thin: unfinished seeds (partial)"))
    if handles:
        # Two entries per column of panels: a wider legend is cut off at the figure's edges (one env: 5.2 inches).
        fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 2 * cols), fontsize="small")
    return fig


def _draw_points(ax, series: PointSeries, positions: np.ndarray, *, connect: bool) -> None:
    colour = arch_colour(series.arch)
    low = np.where(np.isnan(series.low), series.mean, series.low)
    high = np.where(np.isnan(series.high), series.mean, series.high)
    yerr = np.vstack([series.mean - low, high - series.mean])
    ax.errorbar(positions, series.mean, yerr=yerr, fmt="none", ecolor=colour, capsize=4, linewidth=1.4)
    if connect and len(positions) > 1:
        ax.plot(positions, series.mean, color=colour, linewidth=1.0, alpha=0.6)
    partial = np.asarray(series.partial, dtype=bool)
    label = ARCH_LABELS.get(series.arch, series.arch)
    if (~partial).any():
        ax.plot(positions[~partial], series.mean[~partial], "o", color=colour, label=label)
    if partial.any():
        ax.plot(positions[partial], series.mean[partial], "o", mfc="white", color=colour, label=f"{label} (partial)")


def plot_stack_sweep(
    panels: dict[str, Sequence[PointSeries]], *, out_dir: Path, name: str = "stack_sweep"
) -> list[Path]:
    """Final eval return against frame stack on clean observations, one panel per env.

    :param panels: env -> one point series per arch (x are frame stacks)
    :param out_dir: where to write
    :param name: file name without extension
    """
    envs = list(panels)
    fig = Figure(figsize=(5.0 * len(envs), 3.8), layout="constrained")
    axes = fig.subplots(1, len(envs), squeeze=False)[0]
    for ax, env in zip(axes, envs):
        stacks: set[int] = set()
        for s in panels[env]:
            x = np.asarray(s.x, dtype=float)
            stacks.update(int(v) for v in x)
            _draw_points(ax, s, x, connect=True)
        ax.set_xticks(sorted(stacks))
        ax.set_title(f"{env_title(env)}: clean observations")
        ax.set_xlabel("frame stack F")
        ax.set_ylabel("final eval return (mean, t 95% CI)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    return save(fig, out_dir, name)


def plot_ablation(
    panels: dict[str, tuple[Sequence[str], Sequence[PointSeries]]],
    *,
    stacks: dict[str, int],
    out_dir: Path,
    name: str = "ablation",
) -> list[Path]:
    """Final eval return per architecture and noise condition, one panel per env.

    :param panels: env -> (the noise labels on the x axis, in order; one point series per arch
        whose ``x`` are some of those labels)
    :param stacks: the frame stack shown per env (titles)
    :param out_dir: where to write
    :param name: file name without extension
    """
    envs = list(panels)
    widest = max(len(labels) for labels, _ in panels.values())
    fig = Figure(figsize=(max(6.5, 0.9 * widest + 2.5), 3.6 * len(envs)), layout="constrained")
    axes = fig.subplots(len(envs), 1, squeeze=False)[:, 0]
    for ax, env in zip(axes, envs):
        labels, series = panels[env]
        where = {label: i for i, label in enumerate(labels)}
        # Archs side by side within a condition, so their intervals do not hide each other.
        offsets = np.linspace(-0.3, 0.3, len(series)) if len(series) > 1 else np.zeros(1)
        for off, s in zip(offsets, series):
            _draw_points(ax, s, np.array([where[x] for x in s.x], dtype=float) + off, connect=False)
        ax.set_xticks(range(len(labels)), labels, rotation=45, ha="right")
        ax.set_xlim(-0.6, len(labels) - 0.4)
        ax.set_title(f"{env_title(env)}: final return by noise condition (F={stacks.get(env, '?')})")
        ax.set_ylabel("final eval return\n(mean, t 95% CI)")
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize="small", ncols=min(len(series), 3))
    return save(fig, out_dir, name)


def plot_robustness(
    panels: Mapping[tuple[str, str], Sequence[PointSeries]],
    columns: Mapping[str, str],
    envs: Sequence[str],
    *,
    clean: Mapping[str, Mapping[str, float]],
    stacks: Mapping[str, int],
    out_dir: Path,
    name: str = "robustness",
) -> list[Path]:
    """Final eval return against the number of noisy dims: a row per env, a column per noise row.

    :param panels: ``(noise row, env)`` -> one point series per arch, ``x`` the noisy dims
    :param columns: noise row -> its title, in column order
    :param envs: row order
    :param clean: env -> arch -> clean final return at the same stack (dashed level lines)
    :param stacks: the frame stack shown per env (titles)
    """
    cols = list(columns)
    fig = Figure(figsize=(4.0 * len(cols) + 0.6, 3.4 * len(envs) + 0.8), layout="constrained")
    axes = fig.subplots(len(envs), len(cols), squeeze=False, sharey="row")
    archs: dict[str, None] = {}
    any_partial = False
    for i, env in enumerate(envs):
        for j, column in enumerate(cols):
            ax = axes[i][j]
            widths: set[int] = set()
            for s in panels.get((column, env), ()):
                x = np.asarray(s.x, dtype=float)
                widths.update(int(v) for v in x)
                _draw_points(ax, s, x, connect=True)
                archs[s.arch] = None
                any_partial |= any(s.partial)
            here = {s.arch for s in panels.get((column, env), ())}
            for arch, level in clean.get(env, {}).items():
                if arch in here and not np.isnan(level):  # the clean level of an arch this panel shows
                    ax.axhline(level, color=arch_colour(arch), linestyle="--", linewidth=1.0, alpha=0.7)
            if widths:
                ax.set_xscale("log")
                ax.set_xticks(sorted(widths), [str(w) for w in sorted(widths)])
                ax.minorticks_off()
                ax.set_xlim(min(widths) / 1.5, max(widths) * 1.5)
            else:
                ax.text(0.5, 0.5, "no runs", ha="center", va="center", transform=ax.transAxes, color="gray")
            ax.set_title(f"{columns[column]} (F={stacks.get(env, '?')})", fontsize="medium")
            ax.set_xlabel("noisy dims")
            if j == 0:
                ax.set_ylabel(f"{env_title(env)}\nfinal eval return (mean, t 95% CI)")
            ax.grid(alpha=0.3)
    handles = [Line2D([], [], color=arch_colour(a), marker="o", label=ARCH_LABELS.get(a, a)) for a in archs]
    handles.append(Line2D([], [], color="gray", linestyle="--", label="dashed: the arch's clean final return"))
    if any_partial:
        handles.append(Line2D([], [], color="gray", marker="o", mfc="white", linestyle="none",
                              label="hollow: unfinished seeds (partial)"))
    fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 2 * len(cols)), fontsize="small")
    return save(fig, out_dir, name)


def plot_attention(
    *,
    title: str,
    matrix: np.ndarray,
    matrix_step: int,
    noisy_positions: Sequence[int],
    points: Sequence[Any],
    out_dir: Path,
    name: str,
) -> list[Path]:
    """Where one job's attention goes: its mean attention matrix, the mass on noisy keys by
    who is asking, and how peaked attention rows are.

    :param title: figure title (job id and condition)
    :param matrix: d x d mean attention (rows are query tokens, columns key tokens)
    :param matrix_step: timestep of the eval the matrix comes from
    :param noisy_positions: token indices of the noisy features (marked red on both axes)
    :param points: per eval point, an object with ``timestep``, ``all_to_noisy``,
        ``real_to_noisy``, ``noisy_to_noisy`` and ``entropy`` (None where not measured)
    :param out_dir: where to write
    :param name: file name without extension
    """
    d = matrix.shape[0]
    noisy = sorted(p for p in set(noisy_positions) if 0 <= p < d)
    fig = Figure(figsize=(16, 4.8), layout="constrained")
    ax_m, ax_s, ax_h = fig.subplots(1, 3, width_ratios=[1.1, 1.0, 0.8])
    _attention_matrix_panel(fig, ax_m, matrix, matrix_step, noisy)
    _noise_share_panel(ax_s, points, noisy, d)
    _entropy_panel(ax_h, points, d)
    fig.suptitle(title)
    return save(fig, out_dir, name)


def _attention_matrix_panel(fig: Figure, ax_m: Any, matrix: np.ndarray, matrix_step: int, noisy: list[int]) -> None:
    """The mean attention matrix, noisy keys and queries marked along its edges."""
    d = matrix.shape[0]
    image = ax_m.imshow(matrix, cmap="viridis", interpolation="nearest", aspect="equal")
    fig.colorbar(image, ax=ax_m, label="attention weight", shrink=0.85)
    # Thin red strips just outside the top and left edges mark noisy keys and queries;
    # the tick labels move out of their way.
    top, left = ax_m.get_xaxis_transform(), ax_m.get_yaxis_transform()
    for transform, strips in ((top, [Rectangle((p - 0.5, 1.004), 1.0, 0.018) for p in noisy]),
                              (left, [Rectangle((-0.022, p - 0.5), 0.018, 1.0) for p in noisy])):
        # One collection per axis: a hundred noisy features are one artist, not a hundred.
        ax_m.add_collection(PatchCollection(strips, transform=transform, facecolor=NOISE_COLOUR, linewidth=0,
                                            clip_on=False), autolim=False)
    ax_m.tick_params(axis="y", pad=9)
    ax_m.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax_m.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax_m.set_xlabel("key token (feature index)")
    ax_m.set_ylabel("query token (feature index)")
    # Above the red strips that mark noisy keys along the top edge.
    ax_m.set_title(f"mean attention at step {matrix_step:,}", pad=18)
    if noisy:
        ax_m.legend(handles=[Patch(color=NOISE_COLOUR, label=f"noisy feature ({len(noisy)} of {d})")],
                    loc="upper center", bbox_to_anchor=(0.5, -0.12), fontsize="small")


def _noise_share_panel(ax_s: Any, points: Sequence[Any], noisy: list[int], d: int) -> None:
    """The attention mass on noisy keys over training, by who is asking, against the uniform share."""
    uniform = len(noisy) / d
    for attr, style, label in (("real_to_noisy", "o-", "real-feature queries"), ("noisy_to_noisy", "s-", "noisy queries"),
                               ("all_to_noisy", ":", "all queries")):
        series = [(p.timestep, getattr(p, attr)) for p in points if getattr(p, attr) is not None]
        if series:
            ax_s.plot(*zip(*series), style, label=label, color=ATTENTION_GROUP_COLOURS[attr])
    ax_s.axhline(uniform, color="gray", linestyle="--", label=f"uniform share k/d = {len(noisy)}/{d} = {uniform:.2f}")
    ax_s.set_ylim(0.0, 1.0)
    ax_s.set_xlabel("timesteps")
    ax_s.set_ylabel("attention mass on noisy keys")
    ax_s.set_title("attention on noisy features, by who is asking")
    ax_s.grid(alpha=0.3)
    ax_s.legend(fontsize="small")


def _entropy_panel(ax_h: Any, points: Sequence[Any], d: int) -> None:
    """How peaked attention rows are over training, against uniform rows."""
    entropy = [(p.timestep, p.entropy) for p in points if p.entropy is not None]
    if entropy:
        ax_h.plot(*zip(*entropy), "o-", color=ENTROPY_COLOUR, label="mean row entropy")
    else:
        ax_h.text(0.5, 0.5, "not recorded for this job", transform=ax_h.transAxes, ha="center", color="gray")
    ax_h.axhline(float(np.log(d)), color="gray", linestyle="--", label=f"uniform rows: ln {d} = {np.log(d):.2f}")
    ax_h.set_ylim(0.0, 1.08 * float(np.log(d)))  # the uniform line inside the axes, not on its edge
    ax_h.set_xlabel("timesteps")
    ax_h.set_ylabel("entropy (nats)")
    ax_h.set_title("how peaked attention rows are")
    ax_h.grid(alpha=0.3)
    ax_h.legend(fontsize="small")


def plot_diagnostics(
    env_id: str,
    panels: Mapping[tuple[str, str], Sequence[CurveSeries]],
    *,
    titles: Mapping[str, str],
    columns: Mapping[str, str],
    out_dir: Path,
    name: str,
    log_rows: Collection[str] = (),
) -> list[Path]:
    """PPO's diagnostics in one env: a row per logger key (approx KL, clip fraction, entropy loss,
    explained variance), a column per observation setting, one line per condition with its 95% band.

    Colour is the arch's (or the series' own), line style the number of noisy dims as in Fig 4;
    rows share their y axis, so a diagnostic reads across settings.

    :param panels: ``(logger key, column)`` -> the curves of that panel
    :param titles: logger key -> row title, in row order
    :param columns: column -> title, in column order
    :param log_rows: logger keys whose row has a log y axis (gradient norms span decades)
    """
    keys, cols = list(titles), list(columns)
    fig = Figure(figsize=(3.4 * len(cols) + 0.8, 2.3 * len(keys) + 1.4), layout="constrained")
    axes = fig.subplots(len(keys), len(cols), squeeze=False, sharex=True, sharey="row")
    archs: dict[str, None] = {}
    widths: set[int] = set()
    own: dict[str, str] = {}
    any_partial = False
    for i, key in enumerate(keys):
        for j, column in enumerate(cols):
            ax = axes[i][j]
            for s in panels.get((key, column), ()):
                _draw_curve(ax, s, s.colour or arch_colour(s.arch), width_style(s.dims) if s.dims else "-",
                            band_alpha=0.15, marker=width_marker(s.dims) if s.dims else "")
                if s.colour:
                    own.setdefault(s.label, s.colour)
                else:
                    archs[s.arch] = None
                if s.dims:
                    widths.add(s.dims)
                any_partial |= s.partial
            if not panels.get((key, column)):
                ax.text(0.5, 0.5, "not recorded", transform=ax.transAxes, ha="center", color="gray")
            if i == 0:
                ax.set_title(columns[column], fontsize="medium")
            if j == 0:
                ax.set_ylabel(f"{titles[key]}\n({key})", fontsize="small")
            if i == len(keys) - 1:
                ax.set_xlabel("timesteps")
            if key in log_rows and panels.get((key, column)):
                ax.set_yscale("log")
            ax.grid(alpha=0.3)
    _diagnostics_legend(fig, archs, widths, own, any_partial, 2 * len(cols))
    fig.suptitle(f"{env_title(env_id)}: PPO diagnostics (mean over seeds, t 95% band)")
    return save(fig, out_dir, name)


def _diagnostics_legend(fig: Figure, archs: Iterable[str], widths: set[int], own: Mapping[str, str],
                        any_partial: bool, max_columns: int) -> None:
    """The diagnostics figure's legend: the archs' colours, the widths' line styles, the series' own colours."""
    handles = [Patch(color=arch_colour(a), label=ARCH_LABELS.get(a, a)) for a in archs]
    handles += [Line2D([], [], color="black", linestyle=width_style(w), marker=width_marker(w) or None, markersize=4,
                       label=f"{w} noisy dims") for w in sorted(widths)]
    handles += [Line2D([], [], color=c, label=label) for label, c in own.items()]
    if any_partial:
        handles.append(Line2D([], [], color="gray", linewidth=1.1, alpha=0.6, label="thin: unfinished seeds (partial)"))
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), max_columns), fontsize="small")
