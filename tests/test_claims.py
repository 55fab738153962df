"""Claims files: parsing and expansion, the statistics behind a verdict, and verdicts on the shipped example."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from fa_cli.claims import ClaimsError, load_claims, probability_better, welch_interval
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
    assert noise.a.condition == "LunarLanderContinuous-v3|frame_attention|F4|gaussian-100"
    assert noise.b.condition == "LunarLanderContinuous-v3|mlp|F4|gaussian-100"
    zoo = next(c for c in claims if c.id == "ppo-reaches-zoo-score")
    assert zoo.a.frame_stack == 1 and zoo.value == pytest.approx(238.8)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[[claim]]\nid='x'\npaper='p'\ntest='faster'\na={arch='mlp', noise='clean', env='E', frame_stack=1}", "unknown test"),
        ("[[claim]]\nid='x'\npaper='p'\ntest='better'\na={arch='mlp', noise='clean', env='E', frame_stack=1}", "needs condition 'b'"),
        ("[[claim]]\nid='x'\npaper='p'\ntest='at_least'\na={arch='mlp', noise='clean', env='E', frame_stack=1}", "numeric 'value'"),
        ("[[claim]]\nid='x'\npaper='p'\ntest='at_least'\nvalue=1\na={arch='mlp', noise='clean'}", "condition lacks env, frame_stack"),
        ("[[claim]]\nid='x'\npaper='p'\ntest='at_least'\nvalue=1\nfor={k=[1]}\na={arch='{j}', noise='c', env='E', frame_stack=1}", "cannot fill"),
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
    table = (tmp_path / "report" / "claims.md").read_text()
    assert "Welch" in table and "fa-beats-ppo-uniform-20" in table and (tmp_path / "report" / "claims.json").exists()
    assert "claims.md" in (tmp_path / "report" / "index.md").read_text()
