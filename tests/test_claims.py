"""Claims files: parsing and expansion, the statistics behind a verdict, and verdicts on the shipped example."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from fa_cli.claims import (
    ClaimsError, ConditionRef, load_claims, pooled_interval, pooled_probability_better, probability_better, welch_interval,
)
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
    # The example: Frame Attention -53.9 against PPO -109.1 over 3 seeds each, every pair won.
    assert fa.p_better == 1.0 and fa.p_low < 0.6 and fa.effect > 0
    assert fa.verdict in ("supported", "inconclusive") and fa.seeds_a == (3, 3)
    assert (fa.low > 0) == (fa.verdict == "supported")
    assert verdicts["ppo-beats-fa-uniform-20"].verdict == ("contradicted" if fa.verdict == "supported" else "inconclusive")
    assert verdicts["gaussian"].verdict == "inconclusive" and "not planned" in verdicts["gaussian"].why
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
    assert unplanned.verdict == "inconclusive" and "not planned" in unplanned.why and "gaussian-20" in unplanned.why
    table = (tmp_path / "report" / "claims.md").read_text()
    assert "better, pooled over 2" in table and "frame_attention\\|F4\\|{clean,uniform-20}" in table
    assert "Welch" in table and "fa-beats-ppo-uniform-20" in table and (tmp_path / "report" / "claims.json").exists()
    assert "claims.md" in (tmp_path / "report" / "index.md").read_text()
