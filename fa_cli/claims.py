"""The paper's claims as comparisons between conditions, each with an effect and a verdict.

A claims file (TOML) names each claim in the paper's words and says which
conditions it compares and how. ``fa report --claims FILE`` evaluates every
claim on the database's finished seeds. Four tests:

- ``better``: condition ``a`` has a higher final eval return than ``b``;
- ``not_worse``: ``a`` is at most ``margin`` below ``b`` ("higher or comparable");
- ``at_least``: ``a``'s mean final return reaches ``value`` (a published score);
- ``attention_below_uniform``: in ``a``, real-feature queries put less attention
  on noisy keys than the uniform share k/d (the paper's mechanism).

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

import itertools
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.stats

from fa_cli.config import FaError

TESTS = ("better", "not_worse", "at_least", "attention_below_uniform")
VERDICTS = ("supported", "contradicted", "inconclusive")
CONFIDENCE = 0.95
_CONDITION_KEYS = {"env", "arch", "frame_stack", "noise"}


class ClaimsError(FaError, ValueError):
    """A claims file is invalid; the message names the claim and what to fix."""


@dataclass(frozen=True)
class ConditionRef:
    """Which condition a claim means: env, arch, frame stack and noise label (``clean``, ``uniform-20``)."""

    env: str
    arch: str
    frame_stack: int
    noise: str

    @property
    def condition(self) -> str:
        return condition_label(self.env, self.arch, self.frame_stack, self.noise)


def condition_label(env: str, arch: str, frame_stack: Any, noise: str) -> str:
    """A condition's label, ``env|arch|F4|noise`` (a pooled claim's may hold braces, ``F{1,2}``)."""
    return f"{env}|{arch}|F{frame_stack}|{noise}"


Stratum = tuple[ConditionRef, ConditionRef | None]  # (a, b) of one comparison; b None for one-condition tests


@dataclass(frozen=True)
class Claim:
    """One comparison of one claim (a claim with a ``for`` grid is several), over one or more strata.

    :param strata: the (a, b) pairs compared: one, or one per combination of the pooled grid keys
    :param a_label: a's condition label; pooled values shown in braces, e.g. ``...|uniform-{10,20,40,100}``
    :param b_label: b's, or None for a test of one condition
    """

    id: str
    paper: str
    test: str
    strata: tuple[Stratum, ...]
    a_label: str
    b_label: str | None = None
    margin: float = 0.0
    value: float | None = None
    where: str = ""

    @property
    def pooled(self) -> bool:
        return len(self.strata) > 1


@dataclass
class ClaimResult:
    """A claim evaluated on a database.

    :param effect: mean(a) - mean(b) (or mean(a) - value, or real->noisy share - k/d); pooled: the mean over strata
    :param low: lower end of its 95% Welch interval
    :param high: upper end
    :param p_better: P(a seed of a beats a seed of b), ties half; NaN when not a comparison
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
    verdict: str = "inconclusive"
    why: str = ""

    def row(self) -> dict[str, Any]:
        c = self.claim
        out = {
            "id": c.id, "paper": c.paper, "test": c.test, "a": c.a_label, "b": c.b_label,
            "strata": [[a.condition, b.condition if b else None] for a, b in c.strata],
            "margin": c.margin, "value": c.value, "seeds_a": f"{self.seeds_a[0]}/{self.seeds_a[1]}",
            "seeds_b": f"{self.seeds_b[0]}/{self.seeds_b[1]}" if self.seeds_b else None,
            "mean_a": self.mean_a, "mean_b": self.mean_b, "effect": self.effect, "ci_low": self.low,
            "ci_high": self.high, "p_better": self.p_better, "p_ci_low": self.p_low, "p_ci_high": self.p_high,
            "verdict": self.verdict, "why": self.why,
        }
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in out.items()}


# --- reading a claims file ----------------------------------------------------------------


def load_claims(path: Path) -> list[Claim]:
    """Read and expand a claims file. :raises ClaimsError: unreadable or invalid"""
    try:
        if Path(path).exists() and not Path(path).is_file():  # a FIFO would block the read forever
            raise ClaimsError(f"claims file {path} is not a regular file (a FIFO, folder or device): pass a TOML file")
        data = tomllib.loads(Path(path).read_text(encoding="utf-8").removeprefix("\ufeff"))
    except OSError as exc:
        raise ClaimsError(f"cannot read claims file {path}: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ClaimsError(f"claims file {path} is not valid TOML: {exc}") from None
    defaults = data.get("defaults", {})
    entries = data.get("claim", [])
    if not isinstance(entries, list) or not entries:
        raise ClaimsError(f"claims file {path} has no [[claim]] tables")
    claims: list[Claim] = []
    for index, entry in enumerate(entries):
        claims.extend(_expand(entry, defaults, f"{path}: claim {entry.get('id', index + 1)!r}"))
    ids = [c.id for c in claims]
    if len(ids) != len(set(ids)):
        raise ClaimsError(f"claims file {path}: ids must be unique after expansion ({sorted(i for i in ids if ids.count(i) > 1)[0]!r} repeats)")
    return claims


def _expand(entry: dict[str, Any], defaults: dict[str, Any], where: str) -> list[Claim]:
    unknown = set(entry) - {"id", "paper", "source", "test", "a", "b", "margin", "value", "for", "pool"}
    if unknown:
        raise ClaimsError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
    for key in ("id", "paper", "test", "a"):
        if key not in entry:
            raise ClaimsError(f"{where}: missing {key!r}")
    test = entry["test"]
    if test not in TESTS:
        raise ClaimsError(f"{where}: unknown test {test!r}; use one of {', '.join(TESTS)}")
    needs_b = test in ("better", "not_worse")
    if needs_b != ("b" in entry):
        raise ClaimsError(f"{where}: test {test!r} {'needs' if needs_b else 'takes no'} condition 'b'")
    if test == "at_least" and not isinstance(entry.get("value"), (int, float)):
        raise ClaimsError(f"{where}: test 'at_least' needs a numeric 'value'")
    grid = entry.get("for", {})
    if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
        raise ClaimsError(f"{where}: 'for' must map names to non-empty lists, e.g. for = {{ dims = [10, 20] }}")
    pool = entry.get("pool", [])
    if not isinstance(pool, list) or not all(name in grid for name in pool):
        raise ClaimsError(f"{where}: 'pool' must list names of its 'for' grid, e.g. pool = [\"dims\"] with for = {{ dims = [10, 20] }}")
    # In the order written: ids read like the grid, e.g. fa-beats-ppo-uniform-20.
    expanded = [n for n in grid if n not in pool]
    shown = {n: "{" + ",".join(str(v) for v in grid[n]) + "}" for n in pool}  # a pooled key in a label
    claims = []
    for values in itertools.product(*(grid[n] for n in expanded)):
        fill = dict(zip(expanded, values))
        cells = [fill | dict(zip(pool, pooled)) for pooled in itertools.product(*(grid[n] for n in pool))]
        strata = tuple(
            (_condition(entry["a"], defaults, cell, where), _condition(entry["b"], defaults, cell, where) if needs_b else None)
            for cell in cells
        )
        claims.append(
            Claim(
                id=entry["id"] + "".join(f"-{v}" for v in values),
                paper=str(entry["paper"]),
                test=test,
                strata=strata,
                a_label=_label(entry["a"], defaults, fill | shown, where),
                b_label=_label(entry["b"], defaults, fill | shown, where) if needs_b else None,
                margin=float(entry.get("margin", 0.0)),
                value=float(entry["value"]) if "value" in entry else None,
                where=str(entry.get("source", "")),
            )
        )
    return claims


def _filled(raw: Any, defaults: dict[str, Any], fill: dict[str, Any], where: str) -> dict[str, str]:
    """The condition table ``raw`` over the defaults, each value with its placeholders filled."""
    if not isinstance(raw, dict):
        raise ClaimsError(f"{where}: a condition is a table such as {{ arch = \"mlp\", noise = \"clean\" }}")
    merged = {k: v for k, v in defaults.items() if k in _CONDITION_KEYS} | raw
    unknown = set(merged) - _CONDITION_KEYS
    if unknown:
        raise ClaimsError(f"{where}: unknown condition key(s) {', '.join(sorted(unknown))}")
    missing = _CONDITION_KEYS - set(merged)
    if missing:
        raise ClaimsError(f"{where}: condition lacks {', '.join(sorted(missing))} (set it there or in [defaults])")
    try:
        return {k: str(v).format(**fill) for k, v in merged.items()}
    except (KeyError, ValueError) as exc:
        raise ClaimsError(f"{where}: cannot fill the condition {raw}: {exc}") from None


def _condition(raw: Any, defaults: dict[str, Any], fill: dict[str, Any], where: str) -> ConditionRef:
    text = _filled(raw, defaults, fill, where)
    try:
        stack = int(text["frame_stack"])
    except ValueError:
        raise ClaimsError(f"{where}: frame_stack must be a whole number, not {text['frame_stack']!r}") from None
    return ConditionRef(env=text["env"], arch=text["arch"], frame_stack=stack, noise=text["noise"])


def _label(raw: Any, defaults: dict[str, Any], fill: dict[str, Any], where: str) -> str:
    """A condition's label as :attr:`ConditionRef.condition` writes it; pooled values may stand in braces."""
    text = _filled(raw, defaults, fill, where)
    return condition_label(text["env"], text["arch"], text["frame_stack"], text["noise"])


# --- statistics ---------------------------------------------------------------------------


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
        return effect, effect, effect
    df = sum(v for v, _ in parts) ** 2 / sum(v**2 / (n - 1) for v, n in parts if v > 0)
    half = float(scipy.stats.t.ppf(0.5 + confidence / 2, df)) * math.sqrt(se2)
    return effect, effect - half, effect + half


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


# --- evaluation ---------------------------------------------------------------------------


def evaluate(claims: Sequence[Claim], conditions: Sequence[Any]) -> list[ClaimResult]:
    """Evaluate claims on a report's condition summaries (:class:`fa_cli.report.stats.ConditionSummary`).

    A claim names its conditions as they are labelled (``env|arch|F4|uniform-20``), so each
    summary is found by the label its typed condition renders. A condition with several
    budgets is taken at its largest.
    """
    by_condition: dict[str, Any] = {}
    for c in conditions:
        label = c.condition.label
        if label not in by_condition or c.budget > by_condition[label].budget:
            by_condition[label] = c
    return [_evaluate_one(claim, by_condition) for claim in claims]


def _finals(summary: Any) -> np.ndarray:
    """The finished seeds' final returns (a partial summary's unfinished seeds do not count)."""
    return np.empty(0) if summary.partial else summary.finals


def _attention_gaps(summary: Any) -> list[tuple[float, float]]:
    """(real->noisy share, k/d) at the last eval point of each finished seed that has them."""
    last = [r.attention[-1] for r in summary.runs if r.status == "done" and r.attention]
    return [(p.real_to_noisy, p.uniform_share) for p in last if p.real_to_noisy is not None and p.uniform_share is not None]


def _evaluate_one(claim: Claim, by_condition: dict[str, Any]) -> ClaimResult:
    result = ClaimResult(claim)
    pairs = []
    for ref_a, ref_b in claim.strata:
        a = by_condition.get(ref_a.condition)
        b = by_condition.get(ref_b.condition) if ref_b else None
        if a is None or (ref_b is not None and b is None):
            result.why = f"not planned in this database: {ref_a.condition if a is None else ref_b.condition}"
            return result
        pairs.append((a, b))
    summaries = [s for pair in pairs for s in pair if s is not None]
    result.seeds_a = (sum(a.done for a, _ in pairs), sum(a.planned for a, _ in pairs))
    if claim.strata[0][1] is not None:
        result.seeds_b = (sum(b.done for _, b in pairs), sum(b.planned for _, b in pairs))
    short = [s for s in summaries if s.done < s.planned]
    unstarted = [s for s in summaries if s.done == 0]
    if unstarted:
        result.why = "no finished seed yet: " + ", ".join(f"{s.condition.label} 0/{s.planned}" for s in unstarted)
        return result

    if claim.test == "attention_below_uniform":
        shares = [_attention_gaps(a) for a, _ in pairs]
        if not all(shares):
            result.why = "no attention summary with noise in this condition"
            return result
        result.mean_a = float(np.mean([np.mean([s for s, _ in stratum]) for stratum in shares]))
        result.mean_b = float(np.mean([np.mean([u for _, u in stratum]) for stratum in shares]))
        result.effect, result.low, result.high = pooled_interval([([s - u for s, u in stratum], None) for stratum in shares])
        side = (result.high < 0, result.low > 0)  # (claimed side, other side)
    else:
        finals = [(_finals(a), _finals(b) if b is not None else None) for a, b in pairs]
        if any(len(fa) == 0 or (fb is not None and len(fb) == 0) for fa, fb in finals):
            result.why = "no finished seed yet"
            return result
        result.mean_a = float(np.mean([fa.mean() for fa, _ in finals]))
        if claim.test in ("better", "not_worse"):
            result.mean_b = float(np.mean([fb.mean() for _, fb in finals]))
            result.effect, result.low, result.high = pooled_interval(finals)
            result.p_better, result.p_low, result.p_high = pooled_probability_better(finals)
        else:
            assert claim.value is not None
            result.mean_b = claim.value
            result.effect, result.low, result.high = pooled_interval([(fa - claim.value, None) for fa, _ in finals])
        threshold = -claim.margin if claim.test == "not_worse" else 0.0
        side = (result.low > threshold, result.high < threshold)
    if short:
        result.why = "short of seeds: " + ", ".join(f"{s.condition.label} {s.done}/{s.planned}" for s in short)
    elif math.isnan(result.low):
        result.why = "one seed: no interval"
    elif side[0]:
        result.verdict, result.why = "supported", "95% interval on the claimed side"
    elif side[1]:
        result.verdict, result.why = "contradicted", "95% interval on the other side"
    else:
        result.why = "95% interval spans both sides"
    return result


# --- writing ------------------------------------------------------------------------------

RULE = (
    "Effect = mean final eval return of a minus b (at 3 seeds the IQM is the mean), with a Welch t 95% "
    "interval; for `at_least`, a's mean minus the published value; for `attention_below_uniform`, the "
    "share of attention real-feature queries put on noisy keys minus k/d. A claim pooled over several "
    "conditions (strata, e.g. every noise width) takes the mean of the strata's effects, with the variance "
    "of that mean and Satterthwaite's degrees of freedom, and the mean of their P(a>b). Verdict: supported when the "
    "interval lies on the claimed side (> 0; > -margin for `not_worse`; < 0 for attention), contradicted "
    "when it lies entirely on the other side, else inconclusive; a condition short of its planned seeds "
    "is inconclusive. P(a>b) = probability a random seed of a beats one of b, with a score interval that "
    "stays honest at 3 vs 3, where even a clean sweep (P = 1) has a lower bound near 0.5 and an exact "
    "Mann-Whitney test cannot go below p = 0.05 one-sided: three seeds can establish only differences "
    "that are large against the seed-to-seed spread, and can never establish that two conditions are equal."
)


def _num(value: float, digits: int = 1) -> str:
    return "n/a" if value is None or math.isnan(value) else f"{value:,.{digits}f}"


def markdown(results: Sequence[ClaimResult], source: Path) -> str:
    counts = {v: sum(r.verdict == v for r in results) for v in VERDICTS}
    lines = [
        "# Claims",
        "",
        f"From `{source}`: " + ", ".join(f"{n} {v}" for v, n in counts.items()) + ".",
        "",
        RULE,
        "",
        "| Claim (paper's words) | Test | a | b / value | Seeds a, b | Mean a | Mean b | Effect [95% CI] | P(a>b) [95% CI] | Verdict |",
        "|---|---|---|---|---|---:|---:|---|---|---|",
    ]
    last_paper = None
    for r in results:
        c = r.claim
        paper = f"**{c.id}**" + (f": {c.paper}" if c.paper != last_paper else "")
        last_paper = c.paper
        other = c.b_label or (f"{c.value:g}" if c.value is not None else "k/d")
        test = c.test + (f" (margin {c.margin:g})" if c.test == "not_worse" else "")
        seeds = f"{r.seeds_a[0]}/{r.seeds_a[1]}" + (f", {r.seeds_b[0]}/{r.seeds_b[1]}" if r.seeds_b else "")
        digits = 3 if c.test == "attention_below_uniform" else 1
        effect = f"{_num(r.effect, digits)} [{_num(r.low, digits)}, {_num(r.high, digits)}]"
        p = "" if math.isnan(r.p_better) else f"{r.p_better:.2f} [{r.p_low:.2f}, {r.p_high:.2f}]"
        verdict = f"**{r.verdict}**" + (f" ({r.why})" if r.verdict == "inconclusive" and r.why else "")
        cells = [paper, test + (f", pooled over {len(c.strata)}" if c.pooled else ""), f"`{c.a_label}`", f"`{other}`", seeds, _num(r.mean_a, digits), _num(r.mean_b, digits),
                 effect, p, verdict]
        lines.append("| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |")
    return "\n".join(lines) + "\n"


def write(results: Sequence[ClaimResult], source: Path, out_dir: Path) -> list[Path]:
    """Write ``claims.md`` and ``claims.json`` into ``out_dir``."""
    import json

    md, js = out_dir / "claims.md", out_dir / "claims.json"
    md.write_text(markdown(results, source))
    js.write_text(json.dumps({"source": str(source), "rule": RULE, "claims": [r.row() for r in results]}, indent=2) + "\n")
    return [md, js]
