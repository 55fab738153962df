"""The estimators the report's numbers come from: means over seeds with their t intervals, IQM,
AUC, Welch and pooled differences, P(a seed of A beats one of B) with a score interval, and the
curve helpers (moving average, alignment, bands).

Pure functions of arrays: nothing here knows a run, a condition or a claim, so the summaries
(:mod:`fa_cli.report.stats`), the endpoints (:mod:`fa_cli.report.behaviour`), the claims
(:mod:`fa_cli.report.claims`) and the diagnostics all import from here and never from each other
in a circle.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import scipy.stats
from rliable import metrics as rly

CONFIDENCE = 0.95


# --- estimators ---------------------------------------------------------------------------


def t_interval(values: Sequence[float] | np.ndarray, *, axis: int = 0, confidence: float = CONFIDENCE
               ) -> tuple[np.ndarray | float, np.ndarray | float, np.ndarray | float]:
    """The mean over seeds with its Student t interval: (mean, low, high), vectorized along ``axis``.

    mean +/- t_{(1+confidence)/2, n-1} * s / sqrt(n), s the sample std (ddof=1). Every interval
    the report labels 95% for a mean over seeds comes from here.

    :param values: seeds along ``axis`` (e.g. seeds x eval points)
    :param axis: the seeds axis
    :param confidence: the interval's level
    :returns: floats for a 1-D input, else arrays; low and high NaN when there are fewer than 2 seeds
    """
    x = np.asarray(values, dtype=float)
    n = x.shape[axis]
    if n == 0:
        mean = np.full(np.delete(np.array(x.shape), axis), np.nan) if x.ndim > 1 else np.float64(np.nan)
    else:
        mean = x.mean(axis=axis)
    if n < 2:
        nan = np.full(np.shape(mean), np.nan)
        low, high = nan, nan.copy()
    else:
        half = float(scipy.stats.t.ppf(0.5 + confidence / 2, n - 1)) * x.std(axis=axis, ddof=1) / math.sqrt(n)
        low, high = mean - half, mean + half
    if x.ndim <= 1:
        return float(mean), float(low), float(high)
    return np.asarray(mean), np.asarray(low), np.asarray(high)


def iqm(values: Sequence[float]) -> float:
    """Interquartile mean of ``values`` (``rliable.metrics.aggregate_iqm``, runs x 1 task)."""
    return float(rly.aggregate_iqm(np.asarray(values, dtype=float)[:, None]))


def mean_and_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof=1) over seeds; std is NaN for one seed."""
    v = np.asarray(values, dtype=float)
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else math.nan


def curve_auc(timesteps: np.ndarray, values: np.ndarray) -> float:
    """Area under an eval curve over the span of its points, divided by that span.

    That is the mean return over training (a single point is its own mean).

    :param timesteps: eval timesteps, increasing
    :param values: eval returns
    """
    t, y = np.asarray(timesteps, dtype=float), np.asarray(values, dtype=float)
    if len(t) == 0:
        return math.nan
    if len(t) == 1 or t[-1] == t[0]:
        return float(y.mean())
    return float(np.trapezoid(y, t) / (t[-1] - t[0]))


def probability_of_improvement(x: Sequence[float], y: Sequence[float]) -> tuple[float, float, float]:
    """P(a random run of X beats a random run of Y), rliable's estimator, with a 95% interval.

    The interval is the score interval of :func:`probability_better`, not a
    percentile bootstrap: over 3 x 3 seed pairs a bootstrap collapses to [1, 1] whenever
    every pair agrees, while three seeds a side cannot rule out a coin flip.

    :param x: final returns of X's seeds
    :param y: final returns of Y's seeds
    :returns: (estimate, low, high)
    """
    xs, ys = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    estimate = float(rly.probability_of_improvement(xs[:, None], ys[:, None]))
    _, low, high = probability_better(xs, ys)
    return estimate, float(low), float(high)


# --- curves -------------------------------------------------------------------------------


def moving_average(values: np.ndarray, k: int) -> np.ndarray:
    """Trailing moving average over ``k`` points along the last axis (shorter windows at the start).

    Trailing, so a point never averages in evaluations that came after it.
    """
    y = np.asarray(values, dtype=float)
    if k <= 1 or y.shape[-1] == 0:
        return y
    csum = np.cumsum(y, axis=-1)
    shifted = np.zeros_like(csum)
    shifted[..., k:] = csum[..., :-k]
    counts = np.minimum(np.arange(1, y.shape[-1] + 1), k)
    return (csum - shifted) / counts


def align_curves(curves: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray] | None:
    """Put seeds' curves on common timesteps: (grid, runs x grid matrix).

    Seeds of one config evaluate at the same steps, so this is normally exact.
    Otherwise (unfinished seeds, another eval cadence) the grid is every timestep
    inside the range all seeds cover, and each curve is interpolated onto it.
    """
    curves = [(t, y) for t, y in curves if len(t)]
    if not curves:
        return None
    first = curves[0][0]
    if all(len(t) == len(first) and np.array_equal(t, first) for t, _ in curves):
        return first, np.vstack([y for _, y in curves])
    lo, hi = max(t[0] for t, _ in curves), min(t[-1] for t, _ in curves)
    grid = np.unique(np.concatenate([t for t, _ in curves]))
    grid = grid[(grid >= lo) & (grid <= hi)]
    if len(grid) == 0:
        return None
    return grid, np.vstack([np.interp(grid, t, y) for t, y in curves])


def curve_band(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seeds x points -> (mean, low, high) per point, the t interval of :func:`t_interval` at each point;
    one seed has no interval, so its band is its line."""
    mean, low, high = t_interval(np.atleast_2d(matrix), axis=0)
    return mean, np.where(np.isnan(low), mean, low), np.where(np.isnan(high), mean, high)


# --- differences between two samples ---------------------------------------------------------------------------


def welch_interval(a: Sequence[float], b: Sequence[float] | None = None, *, confidence: float = CONFIDENCE
                   ) -> tuple[float, float, float]:
    """mean(a) - mean(b) (or mean(a) alone) with its Welch t interval: (effect, low, high)."""
    return pooled_interval([(a, b)], confidence=confidence)


def pooled_interval(strata: Sequence[tuple[Sequence[float], Sequence[float] | None]], *,
                    confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """The mean over strata of mean(a) - mean(b) (or of mean(a)), with a t interval: (effect, low, high).

    Its variance is that of the mean of independent differences, (1/W^2) sum of
    var(a)/n_a + var(b)/n_b over the W strata, and its degrees of freedom
    Satterthwaite's over all 2W variance terms: Welch's interval at one stratum.
    """
    effect, se, df = pooled_test(strata)
    if not math.isfinite(se):
        return effect, math.nan, math.nan
    if se == 0:
        return effect, effect, effect
    half = float(scipy.stats.t.ppf(0.5 + confidence / 2, df)) * se
    return effect, effect - half, effect + half


def pooled_test(strata: Sequence[tuple[Sequence[float], Sequence[float] | None]]) -> tuple[float, float, float]:
    """The effect of :func:`pooled_interval` with its standard error and degrees of freedom: (effect, se, df)."""
    effects, parts = [], []  # parts: (variance of a mean, sample size) for every sample of every stratum
    for a, b in strata:
        a = np.asarray(a, dtype=float)
        effects.append(float(a.mean()) - (float(np.mean(b)) if b is not None else 0.0))
        for sample in (a,) if b is None else (a, np.asarray(b, dtype=float)):
            parts.append((sample.var(ddof=1) / len(sample) if len(sample) > 1 else math.nan, len(sample)))
    effect = float(np.mean(effects))
    se2 = sum(v for v, _ in parts) / len(strata) ** 2
    if not math.isfinite(se2):
        return effect, math.nan, math.nan
    if se2 == 0:
        return effect, 0.0, math.inf
    df = sum(v for v, _ in parts) ** 2 / sum(v**2 / (n - 1) for v, n in parts if v > 0)
    return effect, math.sqrt(se2), df


def probability_better(a: Sequence[float], b: Sequence[float], *, confidence: float = CONFIDENCE
                       ) -> tuple[float, float, float]:
    """P(a random seed of ``a`` beats one of ``b``), ties half, with a score interval.

    The interval inverts Hanley and McNeil's variance of the Mann-Whitney estimate,
    V(A) = [A(1-A) + (m-1)(A/(2-A) - A^2) + (n-1)(2A^2/(1+A) - A^2)] / (mn),
    evaluated at the candidate A rather than the estimate (Newcombe's score
    method), so it stays honest when every pair agrees.
    """
    return pooled_probability_better([(a, b)], confidence=confidence)


def pooled_probability_better(strata: Sequence[tuple[Sequence[float], Sequence[float]]], *,
                              confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """The mean over strata of P(a seed of ``a`` beats one of ``b`` in the same stratum), with a score interval.

    As :func:`probability_better` (its one-stratum case), with the variance of the mean
    over W strata, (1/W^2) sum of each stratum's V(A) at its own m and n, evaluated at
    the candidate A.
    """
    estimates = []
    p = np.linspace(0.0, 1.0, 20001)
    q1, q2 = p / (2 - p), 2 * p * p / (1 + p)
    variance = np.zeros_like(p)
    for a, b in strata:
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        m, n = len(a), len(b)
        wins = (a[:, None] > b[None, :]).sum() + 0.5 * (a[:, None] == b[None, :]).sum()
        estimates.append(float(wins / (m * n)))
        variance += np.maximum((p * (1 - p) + (m - 1) * (q1 - p * p) + (n - 1) * (q2 - p * p)) / (m * n), 0.0)
    estimate = float(np.mean(estimates))
    variance /= len(strata) ** 2
    z = float(scipy.stats.norm.ppf(0.5 + confidence / 2))
    # The interval is every A whose distance from the estimate is within z standard deviations
    # at A itself; found on a fine grid (the set is an interval around the estimate).
    inside = p[(p - estimate) ** 2 <= z * z * variance]
    low, high = (float(inside.min()), float(inside.max())) if len(inside) else (estimate, estimate)
    return estimate, min(low, estimate), max(high, estimate)
