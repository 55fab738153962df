"""Claims files: parsing and expansion, the statistics behind a verdict, and verdicts on the shipped example."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from fa_cli.report.claims_file import ClaimsError, ConditionRef, load_claims
from fa_cli.report.estimators import pooled_interval, pooled_probability_better, probability_better, welch_interval
from fa_cli.report import build_report

from conftest import REPO


def test_welch_interval_matches_scipy() -> None:
    a, b = [210.0, 250.0, 240.0], [150.0, 230.0, 120.0]
    effect, low, high = welch_interval(a, b)
    ci = scipy.stats.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    assert effect == pytest.approx(np.mean(a) - np.mean(b))
    assert (low, high) == pytest.approx((ci.low, ci.high))
    effect, low, high = welch_interval([1.0, 2.0, 3.0])  # one sample: a t interval of its mean
    assert (effect, low, high) == pytest.approx((2.0, *scipy.stats.ttest_1samp([1, 2, 3], 0).confidence_interval()))


def test_probability_better_stays_honest_at_three_seeds() -> None:
    # A clean sweep of 3 against 3 cannot exclude a coin flip: the lower bound sits near 0.5.
    p, low, high = probability_better([10, 11, 12], [1, 2, 3])
    assert p == 1.0 and high == 1.0 and 0.45 < low < 0.55
    p, low, high = probability_better([1, 2, 3], [1, 2, 3])
    assert p == 0.5 and low < 0.2 and high > 0.8
    # Many seeds narrow it.
    p, low, high = probability_better(np.arange(30) + 100.0, np.arange(30.0))
    assert p == 1.0 and low > 0.9


def test_claims_file_expands_its_grids(tmp_path: Path) -> None:
    claims = load_claims(REPO / "claims" / "lunarlander.toml")
    ids = [c.id for c in claims]
    assert "fa-beats-ppo-uniform-20" in ids and "stack-4-not-worse-1" in ids and len(ids) == len(set(ids))
    noise = next(c for c in claims if c.id == "fa-beats-ppo-gaussian-100")
    (a, b), = noise.strata
    assert a == ConditionRef("LunarLanderContinuous-v3", "frame_attention", 4, "gaussian-100") and b.arch == "mlp"
    assert noise.a_label == a.condition and noise.b_label == b.condition
    zoo = next(c for c in claims if c.id == "ppo-reaches-zoo-score")
    assert zoo.strata[0][0].frame_stack == 1 and zoo.strata[0][1] is None and zoo.value == pytest.approx(238.8)
    # pool = ["dims"]: one claim per noise type, a stratum per width.
    pooled = next(c for c in claims if c.id == "fa-beats-ppo-every-width-uniform")
    assert pooled.pooled and [a.noise for a, _ in pooled.strata] == ["uniform-10", "uniform-20", "uniform-40", "uniform-100"]
    assert all(b.arch == "mlp" and b.noise == a.noise for a, b in pooled.strata)
    assert pooled.a_label == "LunarLanderContinuous-v3|frame_attention|F4|uniform-{10,20,40,100}"
    assert not any(c.id.startswith("fa-beats-ppo-every-width-uniform-") for c in claims)


def test_pooled_interval_is_the_mean_of_the_strata_with_satterthwaite_df() -> None:
    strata = [([210.0, 250.0, 240.0], [150.0, 230.0, 120.0]), ([10.0, 30.0, 20.0, 25.0], [0.0, 5.0, -5.0])]
    effect, low, high = pooled_interval(strata)
    parts = [(np.var(x, ddof=1) / len(x), len(x)) for pair in strata for x in pair]
    se = np.sqrt(sum(v for v, _ in parts)) / 2
    df = sum(v for v, _ in parts) ** 2 / sum(v * v / (n - 1) for v, n in parts)
    assert effect == pytest.approx(np.mean([np.mean(a) - np.mean(b) for a, b in strata]))
    assert (low, high) == pytest.approx((effect - scipy.stats.t.ppf(0.975, df) * se, effect + scipy.stats.t.ppf(0.975, df) * se))
    assert pooled_interval(strata[:1]) == pytest.approx(welch_interval(*strata[0]))
    effect, low, high = pooled_interval([([1.0, 2.0, 3.0], None), ([3.0, 4.0, 5.0], None)])  # one-sample strata
    assert effect == pytest.approx(3.0) and low < 3.0 < high


def test_pooled_probability_narrows_with_strata_and_stays_honest() -> None:
    sweep = ([10.0, 11.0, 12.0], [1.0, 2.0, 3.0])
    _, one_low, _ = pooled_probability_better([sweep])
    p, four_low, high = pooled_probability_better([sweep] * 4)
    assert p == 1.0 and high == 1.0 and one_low < four_low < 1.0  # twelve seeds a side say more than three
    assert pooled_probability_better([sweep]) == probability_better(*sweep)
    p, low, high = pooled_probability_better([sweep, (sweep[1], sweep[0])])  # a sweep each way: a coin flip
    assert p == 0.5 and low < 0.3 and high > 0.7


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[[claim]]\nid='x'\npaper='p'\ntest='faster'\na={arch='mlp', noise='clean', env='E', frame_stack=1}", "unknown test"),
        ("[[claim]]\nid='x'\npaper='p'\ntest='better'\na={arch='mlp', noise='clean', env='E', frame_stack=1}", "needs condition 'b'"),
        ("[[claim]]\nid='x'\npaper='p'\ntest='at_least'\na={arch='mlp', noise='clean', env='E', frame_stack=1}", "numeric 'value'"),
        ("[[claim]]\nid='x'\npaper='p'\ntest='at_least'\nvalue=1\na={arch='mlp', noise='clean'}", "condition lacks env, frame_stack"),
        ("[[claim]]\nid='x'\npaper='p'\ntest='at_least'\nvalue=1\nfor={k=[1]}\na={arch='{j}', noise='c', env='E', frame_stack=1}", "cannot fill"),
        ("[[claim]]\nid='x'\npaper='p'\ntest='at_least'\nvalue=1\nfor={k=[1]}\npool=['j']\na={arch='{k}', noise='c', env='E', frame_stack=1}", "'pool' must list names"),
        ("[[claim]]\nid='x'\npaper='p'\ntest='at_least'\nvalue=1\na={arch='mlp', noise='c', env='E', frame_stack='four'}", "frame_stack must be a whole number"),
        ("nothing = 1", "no [[claim]]"),
        ("[[claim", "not valid TOML"),
    ],
)
def test_bad_claims_files_are_one_clear_error(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "claims.toml"
    path.write_text(text)
    with pytest.raises(ClaimsError, match=message.replace("[", r"\[")):
        load_claims(path)


def test_verdicts_on_the_example_database(tmp_path: Path) -> None:
    copy = tmp_path / "example.sqlite"
    shutil.copy(REPO / "runs.sqlite.example", copy)
    claims_file = tmp_path / "claims.toml"
    claims_file.write_text("""
[defaults]
env = "LunarLanderContinuous-v3"
frame_stack = 4

[[claim]]
id = "fa-beats-ppo-uniform-20"
paper = "Frame Attention outperforms PPO under uniform noise"
test = "better"
a = { arch = "frame_attention", noise = "uniform-20" }
b = { arch = "mlp", noise = "uniform-20" }

[[claim]]
id = "ppo-beats-fa-uniform-20"
paper = "the reverse, to see a contradiction"
test = "better"
a = { arch = "mlp", noise = "uniform-20" }
b = { arch = "frame_attention", noise = "uniform-20" }

[[claim]]
id = "gaussian"
paper = "a condition the example does not plan"
test = "better"
a = { arch = "frame_attention", noise = "gaussian-20" }
b = { arch = "mlp", noise = "gaussian-20" }

[[claim]]
id = "mechanism"
paper = "real-feature queries attend to noise less than uniformly"
test = "attention_below_uniform"
a = { arch = "frame_attention", noise = "uniform-20" }

[[claim]]
id = "fa-vs-ppo"
paper = "per condition, to compare with the pooled claim"
test = "better"
a = { arch = "frame_attention", noise = "{noise}" }
b = { arch = "mlp", noise = "{noise}" }
for = { noise = ["clean", "uniform-20"] }

[[claim]]
id = "fa-vs-ppo-pooled"
paper = "both conditions as one statement"
test = "better"
a = { arch = "frame_attention", noise = "{noise}" }
b = { arch = "mlp", noise = "{noise}" }
for = { noise = ["clean", "uniform-20"] }
pool = ["noise"]

[[claim]]
id = "pooled-with-an-unplanned-stratum"
paper = "one of its conditions is not in the example"
test = "better"
a = { arch = "frame_attention", noise = "{noise}" }
b = { arch = "mlp", noise = "{noise}" }
for = { noise = ["uniform-20", "gaussian-20"] }
pool = ["noise"]
""")
    result = build_report(str(copy), tmp_path / "report", claims_file=claims_file)
    verdicts = {r.claim.id: r for r in result.claims}
    fa = verdicts["fa-beats-ppo-uniform-20"]
    # The example: Frame Attention above PPO over 3 seeds each on the primary endpoint, every pair won.
    assert fa.primary == "eval_last25" and set(fa.endpoints) == {"eval_last25", "eval_final", "train_last10", "eval_auc"}
    assert fa.p_better == 1.0 and fa.p_low < 0.6 and fa.effect > 0
    assert fa.verdict in ("supported", "inconclusive") and fa.seeds_a == (3, 3)
    assert (fa.low > 0) == (fa.verdict == "supported")
    assert verdicts["ppo-beats-fa-uniform-20"].verdict == ("contradicted" if fa.verdict == "supported" else "inconclusive")
    assert verdicts["gaussian"].verdict == "not testable" and "not run" in verdicts["gaussian"].why
    mechanism = verdicts["mechanism"]
    assert mechanism.mean_b == pytest.approx(20 / 28) and mechanism.verdict in ("supported", "contradicted", "inconclusive")
    # Pooled: the mean of the two conditions' effects and P(a>b), their seeds summed, one wider-based interval.
    pooled, parts = verdicts["fa-vs-ppo-pooled"], [verdicts["fa-vs-ppo-clean"], verdicts["fa-vs-ppo-uniform-20"]]
    assert pooled.effect == pytest.approx(np.mean([r.effect for r in parts]))
    assert pooled.p_better == pytest.approx(np.mean([r.p_better for r in parts]))
    assert pooled.mean_a == pytest.approx(np.mean([r.mean_a for r in parts])) and pooled.seeds_a == pooled.seeds_b == (6, 6)
    half = (pooled.high - pooled.low) / 2
    assert 0 < half < max((r.high - r.low) / 2 for r in parts)
    unplanned = verdicts["pooled-with-an-unplanned-stratum"]
    assert unplanned.verdict == "not testable" and "not run" in unplanned.why and "gaussian-20" in unplanned.why
    table = (tmp_path / "report" / "claims.md").read_text()
    assert "better, pooled over 2" in table and "frame_attention\\|F4\\|{clean,uniform-20}" in table
    assert "Welch" in table and "fa-beats-ppo-uniform-20" in table and (tmp_path / "report" / "claims.json").exists()
    assert "claims.md" in (tmp_path / "report" / "index.md").read_text()


# --- endpoints, tests, families and power, on summaries built from runs ---------------------

from fa_cli.report.claims import ClaimsFile, evaluate, seeds_for_power, tally  # noqa: E402
from fa_cli.report.data import Condition, Run  # noqa: E402
from fa_cli.report.stats import summarize  # noqa: E402

ENV = "LunarLanderContinuous-v3"


def _run(job: int, arch: str, dims: int, seed: int, curve: list[float], *, train: float = np.nan,
         steps_per_second: float = 0.0) -> Run:
    condition = Condition(ENV, arch, 4, "uniform" if dims else "none", dims, "append")
    n = len(curve)
    run = Run(job, condition, "p", seed, "done", 1000 * n, 1000 * n, [], None,
              eval_t=np.arange(1, n + 1) * 1000.0, eval_y=np.asarray(curve, dtype=float))
    run.train_last = train
    if steps_per_second:
        run.attempt_steps, run.attempt_seconds = 1000 * n, 1000 * n / steps_per_second
    return run


def _claims(text: str, tmp_path: Path) -> ClaimsFile:
    path = tmp_path / "c.toml"
    path.write_text('[defaults]\nenv = "LunarLanderContinuous-v3"\nframe_stack = 4\n' + text)
    return load_claims(path)


def test_each_endpoint_is_its_own_verdict_and_a_changing_one_is_marked(tmp_path: Path) -> None:
    # a wins on its last 25% of points but loses at the very last eval: endpoint-sensitive.
    runs = [_run(i, "frame_attention", 20, i, [0, 0, 0, 100 + i, 100 - i, 100 + 2 * i, 150 + i, 40 + i]) for i in range(3)]
    runs += [_run(10 + i, "mlp", 20, i, [0, 0, 0, 0, 1 + i, -1 - i, i, 60 + i]) for i in range(3)]
    claims = _claims('[[claim]]\nid="x"\npaper="p"\ntest="better"\na={arch="frame_attention", noise="uniform-20"}\n'
                     'b={arch="mlp", noise="uniform-20"}\n', tmp_path)
    (r,) = evaluate(claims, summarize(runs))
    # 8 points: the last 25% is the last 2.
    assert r.primary == "eval_last25" and r.effect == pytest.approx(65.0)
    assert r.endpoints["eval_final"].effect == pytest.approx(-20.0)
    assert r.verdict == "supported" and r.endpoints["eval_final"].verdict == "contradicted" and r.sensitive
    assert r.endpoints["train_last10"].verdict == "inconclusive"  # no training episodes stored
    assert tally([r])["endpoint_sensitive"] == 1 and tally([r])["headline"] == {"supported": 0, "contradicted": 0, "inconclusive": 0}


def test_holm_within_a_family_matches_statsmodels(tmp_path: Path) -> None:
    from statsmodels.stats.multitest import multipletests

    rng = np.random.default_rng(3)
    runs, text = [], ""
    for k, shift in enumerate([40.0, 12.0, 9.0, 0.0]):
        dims = 10 * (k + 1)
        for s in range(3):
            runs.append(_run(100 * k + s, "frame_attention", dims, s, [0.0] * 3 + list(100 + shift + rng.normal(0, 5, 1))))
            runs.append(_run(100 * k + 50 + s, "mlp", dims, s, [0.0] * 3 + list(100 + rng.normal(0, 5, 1))))
    text = ('[[claim]]\nid="fa"\npaper="p"\ntest="better"\nfamily="noise"\na={arch="frame_attention", noise="uniform-{d}"}\n'
            'b={arch="mlp", noise="uniform-{d}"}\nfor={d=[10, 20, 30, 40]}\n')
    results = evaluate(_claims(text, tmp_path), summarize(runs))
    ps = [r.endpoints["eval_last25"].p for r in results]
    expected = multipletests(ps, alpha=0.05, method="holm")[1]
    assert [r.p_adjusted for r in results] == pytest.approx(list(expected))
    for r, p in zip(results, expected):
        assert r.adjusted == (r.verdict if p < 0.05 else "inconclusive")
        assert (r.verdict == "supported") == (r.low > 0)  # raw p < 0.05 exactly when the interval clears 0
    assert sum(r.adjusted == "supported" for r in results) <= sum(r.verdict == "supported" for r in results)


def test_comparable_slight_trend_and_overhead(tmp_path: Path) -> None:
    runs = []
    for s in range(4):
        for k, dims in enumerate([10, 20, 40, 100]):
            runs.append(_run(100 * k + s, "mlp", dims, s, [200 - 30 * k + s] * 4, steps_per_second=3000 + 10 * s))
            runs.append(_run(100 * k + 50 + s, "frame_attention", dims, s, [200 - 30 * k + 2 * s] * 4,
                             steps_per_second=900 + 10 * s))
    text = """
[[claim]]
id = "same"
paper = "comparable"
test = "comparable"
margin = 20
a = { arch = "frame_attention", noise = "uniform-10" }
b = { arch = "mlp", noise = "uniform-10" }

[[claim]]
id = "slight"
paper = "slightly above"
test = "slightly_better"
margin = 20
a = { arch = "frame_attention", noise = "uniform-10" }
b = { arch = "mlp", noise = "uniform-10" }

[[claim]]
id = "drops"
paper = "drops with width"
test = "trend"
x = "dims"
a = { arch = "mlp", noise = "uniform-{dims}" }
for = { dims = [10, 20, 40, 100] }
pool = ["dims"]

[[claim]]
id = "rises"
paper = "rises with width"
test = "trend"
x = "dims"
direction = "increasing"
a = { arch = "mlp", noise = "uniform-{dims}" }
for = { dims = [10, 20, 40, 100] }
pool = ["dims"]

[[claim]]
id = "cheap"
paper = "minimal overhead"
test = "overhead"
margin = 0.25
a = { arch = "frame_attention", noise = "uniform-{dims}" }
b = { arch = "mlp", noise = "uniform-{dims}" }
for = { dims = [10, 20, 40, 100] }
pool = ["dims"]
"""
    r = {x.claim.id: x for x in evaluate(_claims(text, tmp_path), summarize(runs))}
    assert r["same"].effect == pytest.approx(1.5) and r["same"].verdict == "supported"  # inside (-20, 20)
    assert r["slight"].verdict == "inconclusive" and r["slight"].low < 0 < r["slight"].high < 20
    slope = scipy.stats.linregress(np.log2(np.repeat([10, 20, 40, 100], 4)), [200 - 30 * k + s for k in range(4) for s in range(4)])
    assert r["drops"].effect == pytest.approx(slope.slope) and r["drops"].verdict == "supported"
    assert r["rises"].verdict == "contradicted" and not r["drops"].claim.pooled
    assert r["cheap"].effect > 2.0 and r["cheap"].verdict == "contradicted"  # ~3.3x the time per step
    assert r["cheap"].mean_a < r["cheap"].mean_b  # steps/s


def test_seeds_for_power_matches_the_noncentral_t() -> None:
    from fa_cli.report.claims import EndpointResult

    # An observed difference of one standard error at 3 seeds a side: about 3 * (2.8 / 1)^2 ~ 24 seeds.
    e = EndpointResult(effect=10.0, se=10.0, df=4.0)
    n = seeds_for_power(e, 10.0, 3)
    assert n is not None and 20 <= n <= 30
    se = 10.0 * np.sqrt(3 / n)
    df = 4.0 * (n - 1) / 2
    crit = scipy.stats.t.ppf(0.975, df)
    assert scipy.stats.nct.sf(crit, df, 10 / se) >= 0.8
    assert seeds_for_power(EndpointResult(effect=0.0, se=1.0, df=4.0), 0.0, 3) is None
    assert seeds_for_power(EndpointResult(effect=1.0, se=100.0, df=4.0), 1.0, 3) is None  # beyond 100


def test_holm_adjusted_is_statsmodels_to_the_last_bit() -> None:
    from statsmodels.stats.multitest import multipletests

    from fa_cli.report.claims import holm_adjusted

    rng = np.random.default_rng(7)
    cases = [[0.5], [0.01, 0.04, 0.03, 0.2], [0.02, 0.02, 0.02], [0.9, 0.6, 0.7]]  # ties, and adjusted p's above 1
    cases += [list(rng.uniform(0, 0.2, n)) for n in (2, 5, 12, 40)]
    for ps in cases:
        assert holm_adjusted(ps).tolist() == multipletests(ps, alpha=0.05, method="holm")[1].tolist(), ps


def test_verdicts_on_the_first_seeds_stand_beside_those_on_all(tmp_path: Path) -> None:
    from fa_cli.report.claims import FIRST_SEEDS, attach_first_seeds, markdown

    # Seeds 0-2 spread too wide to decide; seeds 3-9 tight around the same lead: all ten decide it.
    lead = {0: 40.0, 1: -30.0, 2: 60.0, **{s: 25.0 + s for s in range(3, 10)}}
    runs = [_run(s, "frame_attention", 20, s, [lead[s]] * 8) for s in range(10)]
    runs += [_run(100 + s, "mlp", 20, s, [0.0 + (s % 2)] * 8) for s in range(10)]
    claims = _claims('[[claim]]\nid="x"\npaper="p"\ntest="better"\na={arch="frame_attention", noise="uniform-20"}\n'
                     'b={arch="mlp", noise="uniform-20"}\n', tmp_path)
    (everything,) = evaluate(claims, summarize(runs))
    (first,) = evaluate(claims, summarize([r for r in runs if r.seed < FIRST_SEEDS]))
    assert (everything.adjusted, first.adjusted) == ("supported", "inconclusive")
    attach_first_seeds([everything], [first])
    text = markdown([everything], tmp_path / "c.toml")
    assert "On seeds 0-2 alone (the first run's" in text and "0 supported, 0 contradicted, 1 inconclusive" in text
    header, _, row = text.strip().splitlines()[-3:]
    assert "| Seeds 0-2 alone: effect, Holm |" in header and header.count("|") == row.count("|") - row.count("\\|")
    assert f"{first.effect:.1f} [{first.low:.1f}, {first.high:.1f}] **inconclusive**" in row
    assert everything.row()["verdict_holm_first_seeds"] == "inconclusive"
    # Without added seeds the table is as before: no column, no sentence.
    assert "Seeds 0-2 alone" not in markdown([first], tmp_path / "c.toml") and "On seeds 0-2" not in markdown([first], tmp_path / "c.toml")
