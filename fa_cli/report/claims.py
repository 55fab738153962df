"""The paper's claims as comparisons between conditions, each with an effect and a verdict.

A claims file (TOML) names each claim in the paper's words and says which
conditions it compares and how. ``fa report --claims FILE`` evaluates every
claim on the database's finished seeds, on the endpoints the file declares
(``[endpoints]``: a primary and sensitivity endpoints, :data:`fa_cli.report.behaviour.ENDPOINTS`).
The tests:

- ``better``: condition ``a`` scores higher than ``b`` on the endpoint;
- ``not_worse``: ``a`` is at most ``margin`` below ``b`` ("higher or comparable");
- ``comparable``: ``a`` and ``b`` differ by less than ``margin`` either way (equivalence);
- ``slightly_better``: ``a`` is above ``b`` by less than ``margin`` (a lead that is "slight");
- ``at_least``: ``a``'s mean reaches ``value`` (a published score); ``at_most``: stays below it;
- ``trend``: ``a``'s endpoint falls (``direction = "decreasing"``) or rises with log2 of the
  pooled grid key ``x`` (e.g. the noise width), a least-squares slope over every seed;
- ``overhead``: ``a``'s measured time per step is at most ``margin`` (a fraction) above ``b``'s,
  from each job's ended attempts (steps over worker seconds), compared on the log scale;
- ``attention_below_uniform``: in ``a``, real-feature queries put less attention
  on noisy keys than the uniform share k/d (the paper's mechanism).

A claim may pin its own ``endpoint`` (learning speed is the area under the curve); ``overhead`` and
the attention test do not depend on the return endpoint. Every claim belongs to a ``family`` (its
id's stem unless named); Holm's step-down adjustment is applied within each family
(:func:`holm_adjusted`, statsmodels' ``multipletests`` arithmetic), and the headline tally counts the adjusted
verdicts of the per-condition claims whose verdict does not change with the endpoint. Pooled
claims, which reuse the per-condition seeds, are counted apart.

``for`` expands a claim over a grid, one comparison per combination; ``pool``
names grid keys to pool instead of expand ("under every noise width", read as
one statement): the claim's effect is then the mean over the pooled conditions
(strata) of each stratum's effect, every stratum's seeds counting in one
interval.

**The rule, and what three seeds can show.** The effect of a comparison is the
difference of the two conditions' mean final returns (at three seeds the IQM
*is* the mean: rliable trims 25% from each end, nothing of three) with a
Welch t 95% interval, which widens as it should when seeds are few and
disagree; pooled, the mean of the strata's differences with the variance of
that mean and Satterthwaite's degrees of freedom (Welch's interval at one
stratum). A claim is **supported** when the interval lies on the claimed side
(above 0; above ``-margin`` for ``not_worse``; above ``value`` for
``at_least``; below 0 for the attention claim), **contradicted** when it lies
entirely on the other side, and **inconclusive** otherwise, or when a condition
has fewer finished seeds than planned (it is shown, never dropped). Beside it,
P(a > b), the probability that a random seed of ``a`` beats one of ``b``
(ties half), with a score interval (Hanley and McNeil's variance, inverted as
Newcombe does) that does not collapse when all pairs agree: at 3 against 3 a
clean sweep, P = 1, still has a lower bound near 0.5, and an exact
Mann-Whitney test cannot go below p = 0.05 one-sided. Three seeds can
establish a difference only when it is large against the seed-to-seed spread;
they cannot establish that two conditions are equal.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.stats

from fa_cli.report.behaviour import endpoint_text
from fa_cli.report.claims_file import DEFAULT_ENDPOINTS, Claim, ClaimsFile
from fa_cli.report.estimators import CONFIDENCE, pooled_probability_better, pooled_test

VERDICTS = ("supported", "contradicted", "inconclusive", "not testable")
ALPHA = 1 - CONFIDENCE
POWER = 0.80
_ENDPOINT_FREE = ("overhead", "attention_below_uniform")  # tests that do not read a return endpoint


@dataclass
class EndpointResult:
    """One claim on one endpoint: effect, its 95% interval, the test's p and the raw and Holm verdicts.

    :param p: the smaller of the claimed side's and the other side's p (each < 0.05 exactly when the
        95% interval lies on that side), the p Holm adjusts
    :param side: which side that p is for, ``supported`` or ``contradicted``
    """

    effect: float = math.nan
    low: float = math.nan
    high: float = math.nan
    se: float = math.nan
    df: float = math.nan
    p: float = math.nan
    side: str = ""
    p_adjusted: float = math.nan
    verdict: str = "inconclusive"
    adjusted: str = "inconclusive"
    why: str = ""


@dataclass
class ClaimResult:
    """A claim evaluated on a database.

    The flat fields are the primary endpoint's; ``endpoints`` holds every endpoint's.

    :param effect: mean(a) - mean(b) (or mean(a) - value, a slope, a time ratio - 1, or real->noisy share - k/d)
    :param low: lower end of its 95% interval
    :param high: upper end
    :param p_better: P(a seed of a beats a seed of b), ties half; NaN when not a comparison
    :param adjusted: the Holm-adjusted verdict within the claim's family
    :param sensitive: the raw verdict changes with the endpoint
    :param seeds_needed: seeds per side (per condition) an effect of the observed size would need at 80% power
    """

    claim: Claim
    seeds_a: tuple[int, int] = (0, 0)  # (finished, planned), summed over the strata
    seeds_b: tuple[int, int] | None = None
    mean_a: float = math.nan
    mean_b: float = math.nan
    effect: float = math.nan
    low: float = math.nan
    high: float = math.nan
    p_better: float = math.nan
    p_low: float = math.nan
    p_high: float = math.nan
    hedges_g: float = math.nan
    verdict: str = "inconclusive"
    adjusted: str = "inconclusive"
    p_adjusted: float = math.nan
    why: str = ""
    endpoints: dict[str, EndpointResult] = field(default_factory=dict)
    primary: str = ""
    sensitive: bool = False
    seeds_needed: int | None = None
    seeds_now: int = 0  # finished seeds per condition now (the smallest of its conditions)
    # The same claim on the first run's seeds alone (0 to FIRST_SEEDS - 1), where conditions have more.
    first_seeds: ClaimResult | None = None

    def row(self) -> dict[str, Any]:
        c = self.claim
        out = {
            "id": c.id, "paper": c.paper, "test": c.test, "family": c.family, "a": c.a_label, "b": c.b_label,
            "strata": [[a.condition, b.condition if b else None] for a, b in c.strata], "pooled": c.pooled,
            "margin": c.margin, "value": c.value, "seeds_a": f"{self.seeds_a[0]}/{self.seeds_a[1]}",
            "seeds_b": f"{self.seeds_b[0]}/{self.seeds_b[1]}" if self.seeds_b else None,
            "primary_endpoint": self.primary,
            "mean_a": self.mean_a, "mean_b": self.mean_b, "effect": self.effect, "ci_low": self.low,
            "ci_high": self.high, "hedges_g": self.hedges_g,
            "p_better": self.p_better, "p_ci_low": self.p_low, "p_ci_high": self.p_high,
            "verdict": self.verdict, "verdict_holm": self.adjusted, "p_holm": self.p_adjusted,
            "endpoint_sensitive": self.sensitive, "seeds_needed_per_side": self.seeds_needed, "why": self.why,
            "verdict_holm_first_seeds": self.first_seeds.adjusted if self.first_seeds else None,
            "endpoints": {name: {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in vars(e).items()}
                          for name, e in self.endpoints.items()},
        }
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in out.items()}


# --- evaluation ---------------------------------------------------------------------------


def evaluate(claims: ClaimsFile | Sequence[Claim], conditions: Sequence[Any]) -> list[ClaimResult]:
    """Evaluate claims on a report's condition summaries (:class:`fa_cli.report.stats.ConditionSummary`).

    Every claim is evaluated on the primary and each sensitivity endpoint (or on its pinned one);
    Holm's adjustment then runs within each family and endpoint. A claim names its conditions as
    they are labelled (``env|arch|F4|uniform-20``); a condition with several budgets is taken at its largest.
    """
    if not isinstance(claims, ClaimsFile):
        claims = ClaimsFile(DEFAULT_ENDPOINTS[0], DEFAULT_ENDPOINTS[1], tuple(claims))
    by_condition: dict[str, Any] = {}
    for c in conditions:
        label = c.condition.label
        if label not in by_condition or c.budget > by_condition[label].budget:
            by_condition[label] = c
    results = []
    for claim in claims:
        result = ClaimResult(claim)
        if claim.test in _ENDPOINT_FREE:
            names = ["-"]
        elif claim.endpoint:
            names = [claim.endpoint]
        else:
            names = [claims.primary, *claims.sensitivity]
        result.primary = names[0]
        for name in names:
            result.endpoints[name] = _evaluate_one(claim, by_condition, name, result)
        results.append(result)
    _holm(results)
    for r in results:
        first = r.endpoints[r.primary]
        r.effect, r.low, r.high, r.verdict, r.adjusted, r.p_adjusted, r.why = (
            first.effect, first.low, first.high, first.verdict, first.adjusted, first.p_adjusted, first.why)
        r.sensitive = len({e.verdict for e in r.endpoints.values()}) > 1
        if r.verdict == "inconclusive" and math.isfinite(first.p) and r.seeds_now >= 2:
            r.seeds_needed = seeds_for_power(first, _threshold_distance(r.claim, first), r.seeds_now)
    return results


def holm_adjusted(ps: Sequence[float]) -> np.ndarray:
    """Holm's step-down adjusted p's, in the order given: statsmodels' ``multipletests(ps, method="holm")[1]``,
    the same arithmetic in the same order (so the same floats), without its ``gc.collect()`` per call,
    which costs a report with matplotlib's figures in memory some 0.15 s for each family and endpoint."""
    p = np.asarray(ps, dtype=float)
    order = np.argsort(p)
    adjusted = np.maximum.accumulate(np.take(p, order) * np.arange(len(p), 0, -1))
    adjusted[adjusted > 1] = 1
    out = np.empty_like(adjusted)
    out[order] = adjusted
    return out


def _holm(results: Sequence[ClaimResult]) -> None:
    """Holm-adjust each family's p's, endpoint by endpoint; an adjusted p < 0.05 keeps its side's verdict."""
    groups: dict[tuple[str, str], list[EndpointResult]] = {}
    for r in results:
        for name, e in r.endpoints.items():
            groups.setdefault((r.claim.family, name), []).append(e)
            e.adjusted = e.verdict if e.verdict == "not testable" else "inconclusive"
    for members in groups.values():
        tested = [e for e in members if math.isfinite(e.p)]
        if not tested:
            continue
        adjusted = holm_adjusted([e.p for e in tested])
        for e, p in zip(tested, adjusted):
            e.p_adjusted = float(p)
            if e.verdict in ("supported", "contradicted") and p < ALPHA:
                e.adjusted = e.verdict


def _threshold_distance(claim: Claim, e: EndpointResult) -> float:
    """How far the effect lies from the bound a decisive verdict needs to clear (the nearer one)."""
    if claim.test == "not_worse":
        return abs(e.effect + claim.margin)
    if claim.test == "comparable":
        return abs(claim.margin - abs(e.effect))
    if claim.test == "slightly_better":
        return min(abs(e.effect), abs(claim.margin - e.effect))
    if claim.test == "overhead":
        return abs(math.log1p(claim.margin) - math.log1p(e.effect))
    return abs(e.effect)


def seeds_for_power(e: EndpointResult, distance: float, n_now: int, *, power: float = POWER, limit: int = 100) -> int | None:
    """Seeds per condition at which an effect ``distance`` from its bound is decided with ``power``.

    The standard error is scaled as 1/sqrt(n) from the one observed at ``n_now`` seeds (and the
    degrees of freedom in proportion to n - 1); power is that of the two-sided 95% t test against the
    bound, from the noncentral t (``scipy.stats.nct``). None: more than ``limit``, or no effect at all.
    """
    if not (math.isfinite(distance) and distance > 0 and math.isfinite(e.se) and e.se > 0):
        return None
    for n in range(max(2, n_now), limit + 1):
        se = e.se * math.sqrt(n_now / n)
        df = max(1.0, e.df * (n - 1) / max(1, n_now - 1))
        crit = float(scipy.stats.t.ppf(1 - ALPHA / 2, df))
        achieved = float(scipy.stats.nct.sf(crit, df, distance / se) + scipy.stats.nct.cdf(-crit, df, distance / se))
        if achieved >= power:
            return n
    return None


def _values(summary: Any, endpoint: str) -> np.ndarray:
    """The finished seeds' values of ``endpoint`` (a partial summary's unfinished seeds do not count)."""
    return np.empty(0) if summary.partial else summary.endpoint(endpoint)


def _attention_gaps(summary: Any) -> list[tuple[float, float]]:
    """(real->noisy share, k/d) at the last eval point of each finished seed that has them."""
    last = [r.attention[-1] for r in summary.runs if r.status == "done" and r.attention]
    return [(p.real_to_noisy, p.uniform_share) for p in last if p.real_to_noisy is not None and p.uniform_share is not None]


def _log_time_per_step(summary: Any) -> np.ndarray:
    rates = np.array([r.steps_per_second for r in summary.runs if r.status == "done"], dtype=float)
    rates = rates[np.isfinite(rates) & (rates > 0)]
    return -np.log(rates)


def _t_sides(effect: float, se: float, df: float, below: float = -math.inf, above: float = math.inf) -> tuple[float, float]:
    """One-sided p's, doubled so that each is < 0.05 exactly when the 95% interval clears its bound:
    (p against "the mean is above ``below``", p against "the mean is below ``above``"); a bound left at
    infinity gives 1."""
    if se == 0:
        return (0.0 if effect > below else 1.0), (0.0 if effect < above else 1.0)
    p_above = 2 * float(scipy.stats.t.sf((effect - below) / se, df)) if math.isfinite(below) else 1.0
    p_below = 2 * float(scipy.stats.t.cdf((effect - above) / se, df)) if math.isfinite(above) else 1.0
    return min(1.0, p_above), min(1.0, p_below)


def _evaluate_one(claim: Claim, by_condition: dict[str, Any], endpoint: str, result: ClaimResult) -> EndpointResult:
    out = EndpointResult()
    if endpoint != result.primary:  # the means, seeds and P(a>b) shown are the primary endpoint's
        result = ClaimResult(claim, primary=result.primary)
    pairs = _pairs(claim, by_condition, out)
    if pairs is None:
        return out
    summaries = [s for pair in pairs for s in pair if s is not None]
    result.seeds_a = (sum(a.done for a, _ in pairs), sum(a.planned for a, _ in pairs))
    if claim.strata[0][1] is not None:
        result.seeds_b = (sum(b.done for _, b in pairs), sum(b.planned for _, b in pairs))
    result.seeds_now = min(s.done for s in summaries)
    unstarted = [s for s in summaries if s.done == 0]
    if unstarted:
        out.why = "no finished seed yet: " + ", ".join(f"{s.condition.label} 0/{s.planned}" for s in unstarted)
        return out
    if claim.test == "attention_below_uniform":
        sides = _attention_test(pairs, result, out)
    elif claim.test == "overhead":
        sides = _overhead_test(claim, pairs, result, out)
    else:
        sides = _return_test(claim, pairs, endpoint, result, out)
    if sides is None:  # out.why says what is missing
        return out
    if claim.test != "overhead":
        _fill_interval(out, out.effect)
    _decide(out, *sides, short=[s for s in summaries if s.done < s.planned])
    return out


def _pairs(claim: Claim, by_condition: dict[str, Any], out: EndpointResult) -> list[tuple[Any, Any]] | None:
    """Each stratum's (a, b) summaries; None, with ``out`` not testable, when a condition did not run."""
    pairs = []
    for ref_a, ref_b in claim.strata:
        a = by_condition.get(ref_a.condition)
        b = by_condition.get(ref_b.condition) if ref_b else None
        if a is None or (ref_b is not None and b is None):
            out.verdict = "not testable"
            out.why = f"not run: {ref_a.condition if a is None else ref_b.condition} is not in this database"
            return None
        pairs.append((a, b))
    return pairs


def _attention_test(pairs: list[tuple[Any, Any]], result: ClaimResult, out: EndpointResult) -> tuple[float, float] | None:
    """Real-feature queries' attention on noisy keys against the uniform share: (claimed, other) p-values."""
    shares = [_attention_gaps(a) for a, _ in pairs]
    if not all(shares):
        out.why = "no attention summary with noise in this condition"
        return None
    result.mean_a = float(np.mean([np.mean([s for s, _ in stratum]) for stratum in shares]))
    result.mean_b = float(np.mean([np.mean([u for _, u in stratum]) for stratum in shares]))
    samples = [([s - u for s, u in stratum], None) for stratum in shares]
    out.effect, out.se, out.df = pooled_test(samples)
    return _t_sides(-out.effect, out.se, out.df, below=0.0)[0], _t_sides(out.effect, out.se, out.df, below=0.0)[0]


def _overhead_test(claim: Claim, pairs: list[tuple[Any, Any]], result: ClaimResult, out: EndpointResult
                   ) -> tuple[float, float] | None:
    """Time per step of a against b, on the log scale, against the margin: (claimed, other) p-values."""
    logs = [(_log_time_per_step(a), _log_time_per_step(b)) for a, b in pairs]
    if any(len(x) < 1 or len(y) < 1 for x, y in logs):
        out.why = "no measured attempt yet"
        return None
    result.mean_a = float(np.mean([np.exp(-x).mean() for x, _ in logs]))  # steps/s
    result.mean_b = float(np.mean([np.exp(-y).mean() for _, y in logs]))
    log_effect, out.se, out.df = pooled_test(logs)
    out.effect = math.expm1(log_effect)
    bound = math.log1p(claim.margin)
    sides = _t_sides(log_effect, out.se, out.df, above=bound)[1], _t_sides(log_effect, out.se, out.df, below=bound)[0]
    _fill_interval(out, log_effect, transform=math.expm1)
    return sides


def _return_test(claim: Claim, pairs: list[tuple[Any, Any]], endpoint: str, result: ClaimResult,
                 out: EndpointResult) -> tuple[float, float] | None:
    """The tests on a return endpoint (better, not_worse, comparable, slightly_better, at_least,
    at_most, trend): (claimed, other) p-values."""
    test = claim.test
    values = [(_values(a, endpoint), _values(b, endpoint) if b is not None else None) for a, b in pairs]
    if any(len(va) == 0 or (vb is not None and len(vb) == 0) for va, vb in values):
        out.why = f"no finished seed with endpoint {endpoint}"
        return None
    result.mean_a = float(np.mean([va.mean() for va, _ in values]))
    if test == "trend" and len(set(claim.xs)) < 2:
        out.why = "a trend needs two widths or more"
        return None
    if test == "trend":
        x = np.concatenate([np.full(len(va), math.log2(xv)) for (va, _), xv in zip(values, claim.xs)])
        y = np.concatenate([va for va, _ in values])
        fit = scipy.stats.linregress(x, y)
        out.effect, out.se, out.df = float(fit.slope), float(fit.stderr), float(len(y) - 2)
        sign = -1.0 if claim.direction == "decreasing" else 1.0
        return (_t_sides(sign * out.effect, out.se, out.df, below=0.0)[0],
                _t_sides(-sign * out.effect, out.se, out.df, below=0.0)[0])
    if test in ("at_least", "at_most"):
        assert claim.value is not None
        result.mean_b = claim.value
        out.effect, out.se, out.df = pooled_test([(va - claim.value, None) for va, _ in values])
        above, below = _t_sides(out.effect, out.se, out.df, below=0.0)[0], _t_sides(out.effect, out.se, out.df, above=0.0)[1]
        return (above, below) if test == "at_least" else (below, above)
    result.mean_b = float(np.mean([vb.mean() for _, vb in values]))
    out.effect, out.se, out.df = pooled_test(values)
    result.p_better, result.p_low, result.p_high = pooled_probability_better(values)
    result.hedges_g = hedges_g(values)
    m, e, se, df = claim.margin, out.effect, out.se, out.df
    if test == "better":
        return _t_sides(e, se, df, below=0.0)[0], _t_sides(e, se, df, above=0.0)[1]
    if test == "not_worse":
        return _t_sides(e, se, df, below=-m)[0], _t_sides(e, se, df, above=-m)[1]
    if test == "comparable":  # inside (-m, m): both one-sided tests (TOST); outside: either
        return (max(_t_sides(e, se, df, below=-m)[0], _t_sides(e, se, df, above=m)[1]),
                min(_t_sides(e, se, df, below=m)[0], _t_sides(e, se, df, above=-m)[1]))
    # slightly_better: inside (0, m)
    return (max(_t_sides(e, se, df, below=0.0)[0], _t_sides(e, se, df, above=m)[1]),
            min(_t_sides(e, se, df, below=m)[0], _t_sides(e, se, df, above=0.0)[1]))


def _decide(out: EndpointResult, claimed: float, other: float, *, short: list[Any]) -> None:
    """The verdict from the one-sided p-values of the claimed side and the other."""
    out.p, out.side = (claimed, "supported") if claimed <= other else (other, "contradicted")
    if not math.isfinite(out.se):
        out.p = math.nan
    if short:
        out.why = "short of seeds: " + ", ".join(f"{s.condition.label} {s.done}/{s.planned}" for s in short)
        out.p = math.nan
    elif not math.isfinite(out.se):
        out.why = "one seed: no interval"
    elif out.p < ALPHA:
        out.verdict = out.side
        out.why = "95% interval on the claimed side" if out.side == "supported" else "95% interval on the other side"
    else:
        out.why = "95% interval spans the bound"


def _fill_interval(out: EndpointResult, centre: float, transform: Any = None) -> None:
    if not math.isfinite(out.se):
        return
    half = float(scipy.stats.t.ppf(0.5 + CONFIDENCE / 2, out.df)) * out.se if out.se > 0 else 0.0
    low, high = centre - half, centre + half
    out.low, out.high = (transform(low), transform(high)) if transform else (low, high)


def hedges_g(strata: Sequence[tuple[np.ndarray, np.ndarray]]) -> float:
    """The standardized difference, mean over strata of (mean a - mean b) / pooled sd, small-sample corrected."""
    values = []
    for a, b in strata:
        na, nb = len(a), len(b)
        if na < 2 or nb < 2:
            return math.nan
        sd = math.sqrt(((na - 1) * np.var(a, ddof=1) + (nb - 1) * np.var(b, ddof=1)) / (na + nb - 2))
        if sd == 0:
            return math.nan
        values.append((np.mean(a) - np.mean(b)) / sd * (1 - 3 / (4 * (na + nb) - 9)))
    return float(np.mean(values))


# --- writing ------------------------------------------------------------------------------

RULE = (
    "Each claim is judged on the endpoint the claims file names before the tally is read (the primary), and "
    "shown under each sensitivity endpoint beside it. Effect = a minus b on that endpoint, mean over seeds, with a "
    "Welch t 95% interval; for `at_least` and `at_most`, a's mean minus the value; for `trend`, the least-squares slope "
    "of the endpoint per doubling of the width over every seed (t interval, N - 2 df); for `overhead`, a's time per "
    "step over b's minus 1 (Welch on log time per step); for `attention_below_uniform`, the share of attention "
    "real-feature queries put on noisy keys minus k/d. A claim pooled over several conditions (strata) takes the mean "
    "of the strata's effects with the variance of that mean and Satterthwaite's degrees of freedom. Raw verdict: "
    "supported when the interval lies on the claimed side of its bound (> 0; > -margin for `not_worse`; < 0 for `at_most`; inside "
    "(-margin, margin) for `comparable`; inside (0, margin) for `slightly_better`; < margin for `overhead`; < 0 for "
    "attention), contradicted when it lies entirely on the other side, else inconclusive; a condition short of its "
    "planned seeds is inconclusive, and a condition the database never ran makes the claim not testable. Holm: "
    "within each family, each claim's p (< 0.05 exactly when its interval clears the bound on that side) is "
    "Holm-adjusted; the adjusted verdict keeps a decisive raw verdict only where the adjusted p stays below 0.05. "
    "Endpoint-sensitive: the raw verdict differs between endpoints; such claims are left out of the headline tally. "
    "Pooled claims reuse the per-condition seeds and are counted apart. P(a>b) = probability a random seed of a beats "
    "one of b, with a score interval that stays honest at 3 vs 3. g = Hedges' standardized difference. Seeds needed: "
    "for an inconclusive claim, the seeds per condition at which an effect of the observed size, with the observed "
    "seed-to-seed spread, would be decided at 80% power (two-sided 95% t test against the bound); the target is "
    "fixed now, from this table, and runs are never stopped by watching results come in, which would void the "
    "intervals' 95%."
)


def _num(value: float, digits: int = 1) -> str:
    return "n/a" if value is None or math.isnan(value) else f"{value:,.{digits}f}"


# The first run's seeds per condition: where more were planned, claims.md shows the verdicts on these
# alone beside those on all (which stay inconclusive until the added seeds are done), so that the first
# run's verdicts stay in view and what the added seeds changed is visible.
FIRST_SEEDS = 3


def attach_first_seeds(results: Sequence[ClaimResult], first: Sequence[ClaimResult]) -> None:
    """Give each result its claim's result on the first run's seeds (``first``, the same claims)."""
    by_id = {r.claim.id: r for r in first}
    for r in results:
        r.first_seeds = by_id.get(r.claim.id)


def tally(results: Sequence[ClaimResult]) -> dict[str, Any]:
    """The headline counts: Holm-adjusted primary verdicts of the per-condition claims not endpoint-sensitive;
    the endpoint-sensitive, pooled and not-testable claims counted apart; and the raw primary counts."""
    single = [r for r in results if not r.claim.pooled]
    headline = [r for r in single if not r.sensitive and r.verdict != "not testable"]
    return {
        "headline": {v: sum(r.adjusted == v for r in headline) for v in VERDICTS[:3]},
        "endpoint_sensitive": sum(r.sensitive for r in single),
        "not_testable": sum(r.verdict == "not testable" for r in results),
        "pooled": {v: sum(r.adjusted == v for r in results if r.claim.pooled) for v in VERDICTS},
        "raw_primary": {v: sum(r.verdict == v for r in results) for v in VERDICTS},
    }


def _endpoint_cell(r: ClaimResult, name: str) -> str:
    e = r.endpoints.get(name)
    if e is None:
        return ""
    digits = 3 if r.claim.test in ("attention_below_uniform", "overhead") else 1
    return f"{_num(e.effect, digits)} [{_num(e.low, digits)}, {_num(e.high, digits)}] {e.verdict}"


def markdown(results: Sequence[ClaimResult], source: Path, primary: str = DEFAULT_ENDPOINTS[0],
             sensitivity: Sequence[str] = DEFAULT_ENDPOINTS[1]) -> str:

    t = tally(results)
    first_head = _first_seeds_head(results)
    head = ", ".join(f"{n} {v}" for v, n in t["headline"].items())
    pooled = ", ".join(f"{n} {v}" for v, n in t["pooled"].items() if n)
    lines = [
        "# Claims",
        "",
        f"From `{source}`. **Headline** (per-condition claims, Holm-adjusted within their families, on the primary "
        f"endpoint, endpoint-sensitive claims left out): {head}. Endpoint-sensitive: {t['endpoint_sensitive']}. "
        f"Not testable (the runs do not exist): {t['not_testable']}. Pooled claims, counted apart: {pooled or 'none'}."
        + _first_seeds_tally(results),
        "",
        f"Primary endpoint: `{primary}`, {endpoint_text(primary)}. Sensitivity endpoints: "
        + "; ".join(f"`{n}`, {endpoint_text(n)}" for n in sensitivity) + ". A claim pinned to its own endpoint says so "
        "in its Test cell" + "".join(sorted({f"; `{r.claim.endpoint}`: {endpoint_text(r.claim.endpoint)}" for r in results
                                             if r.claim.endpoint and r.claim.endpoint not in (primary, *sensitivity)})) + ".",
        "",
        RULE,
        "",
        "| Claim (paper's words) | Family | Test | a | b / value | Seeds a, b | Mean a | Mean b | Effect [95% CI] (primary) "
        "| g | P(a>b) [95% CI] | Verdict raw / Holm | " + first_head
        + " | ".join(f"`{n}`" for n in sensitivity) + " | Seeds needed (80% power) |",
        "|" + "---|" * (13 + len(sensitivity) + bool(first_head)),
    ]
    last_paper = None
    for r in results:
        c = r.claim
        paper = f"**{c.id}**" + (f": {c.paper}" if c.paper != last_paper else "")
        last_paper = c.paper
        other = c.b_label or (f"{c.value:g}" if c.value is not None else "k/d" if c.test == "attention_below_uniform" else "-")
        test = c.test + (f" (margin {c.margin:g})" if c.margin else "") + (f" ({c.direction} in log2 of the width)" if c.test == "trend" else "")
        if c.pooled:
            test += f", pooled over {len(c.strata)}"
        if c.endpoint:
            test += f", on `{c.endpoint}`"
        seeds = f"{r.seeds_a[0]}/{r.seeds_a[1]}" + (f", {r.seeds_b[0]}/{r.seeds_b[1]}" if r.seeds_b else "")
        digits = 3 if c.test in ("attention_below_uniform", "overhead") else 1
        effect = f"{_num(r.effect, digits)} [{_num(r.low, digits)}, {_num(r.high, digits)}]"
        p = "" if math.isnan(r.p_better) else f"{r.p_better:.2f} [{r.p_low:.2f}, {r.p_high:.2f}]"
        verdict = f"{r.verdict} / **{r.adjusted}**" + (" (endpoint-sensitive)" if r.sensitive else "")
        if r.verdict in ("inconclusive", "not testable") and r.why:
            verdict += f" ({r.why})"
        needed = ("" if r.verdict != "inconclusive" else
                  f"{r.seeds_needed}" if r.seeds_needed else "> 100 or no effect")
        first = [] if not first_head else [
            f"{_num(r.first_seeds.effect, digits)} [{_num(r.first_seeds.low, digits)}, {_num(r.first_seeds.high, digits)}] "
            f"**{r.first_seeds.adjusted}**" if r.first_seeds else "-"]
        cells = [paper, c.family, test, f"`{c.a_label}`", f"`{other}`", seeds, _num(r.mean_a, digits),
                 _num(r.mean_b, digits), effect, _num(r.hedges_g, 2), p, verdict, *first,
                 *(_endpoint_cell(r, n) for n in sensitivity), needed]
        lines.append("| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |")
    return "\n".join(lines) + "\n"


def _first_seeds_head(results: Sequence[ClaimResult]) -> str:
    return f"Seeds 0-{FIRST_SEEDS - 1} alone: effect, Holm | " if any(r.first_seeds for r in results) else ""


def _first_seeds_tally(results: Sequence[ClaimResult]) -> str:
    first = [r.first_seeds for r in results if r.first_seeds is not None]
    if not first:
        return ""
    head = ", ".join(f"{n} {v}" for v, n in tally(first)["headline"].items())
    return (f" On seeds 0-{FIRST_SEEDS - 1} alone (the first run's, before seeds were added for its inconclusive "
            f"claims): {head}, in the column beside the verdicts.")


def write(results: Sequence[ClaimResult], source: Path, out_dir: Path, claims_file: ClaimsFile | None = None) -> list[Path]:
    """Write ``claims.md`` and ``claims.json`` into ``out_dir``."""
    import json

    primary, sensitivity = (claims_file.primary, claims_file.sensitivity) if claims_file else DEFAULT_ENDPOINTS
    md, js = out_dir / "claims.md", out_dir / "claims.json"
    md.write_text(markdown(results, source, primary, sensitivity))
    js.write_text(json.dumps({"source": str(source), "rule": RULE, "primary_endpoint": primary,
                              "sensitivity_endpoints": list(sensitivity), "tally": tally(results),
                              "claims": [r.row() for r in results]}, indent=2) + "\n")
    return [md, js]
