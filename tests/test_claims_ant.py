"""claims/ant.toml on a tiny real Ant database: every claim evaluates (inconclusive at this size)."""

from __future__ import annotations

from pathlib import Path

import pytest

from fa_cli.report import build_report
from fa_cli.report.claims_file import load_claims

from conftest import REPO, run_fa

SPEC = """
[defaults]
seeds = [0, 1]
env = "AntBulletEnv-v0"
eval_points = 2
eval_episodes = 1
n_envs = 2
timesteps = 512
ppo = { n_steps = 128, batch_size = 64, n_epochs = 2 }
arch = ["mlp", "frame_attention"]
frame_stack = 4

[[phase]]
name = "clean"

[[phase]]
name = "ramp"
noise = { type = "ramp", dims = [20] }

[[phase]]
name = "ramp-additive"
noise = { type = "ramp", dims = [20], mode = "corrupt" }
"""


def test_ant_claims_file_reads_and_defines_its_thresholds() -> None:
    claims = load_claims(REPO / "claims" / "ant.toml")
    ids = {c.id for c in claims}
    assert {"ppo-reaches-zoo-score", "clean-ppo-above-fa", "clean-ppo-lead-slight", "ramp-rewards-comparable-ramp-20",
            "ramp-ppo-stationary-ramp-20-corrupt", "ramp-fa-walks-ramp-20", "ramp-fa-moves-further-ramp-20-corrupt"} <= ids
    walks = next(c for c in claims if c.id == "ramp-fa-walks-ramp-20")
    still = next(c for c in claims if c.id == "ramp-ppo-stationary-ramp-20")
    assert walks.value == still.value == 1.0 and walks.endpoint == still.endpoint == "distance_last25"
    assert next(c for c in claims if c.id == "ppo-reaches-zoo-score").endpoint == "eval_at_2000000"
    assert "stationary: under 1 m forward" in (REPO / "claims" / "ant.toml").read_text()


@pytest.mark.slow
def test_every_ant_claim_evaluates_on_a_tiny_real_run(tmp_path: Path) -> None:
    db = f"sqlite:///{tmp_path / 'ant.sqlite'}"
    (tmp_path / "spec.toml").write_text(SPEC)
    assert run_fa("plan", str(tmp_path / "spec.toml"), "--db", db).returncode == 0
    work = run_fa("work", "--db", db, "--workers", "2", "--exit-when-empty")
    assert work.returncode == 0, work.stdout + work.stderr
    result = build_report(db, tmp_path / "report", claims_file=REPO / "claims" / "ant.toml")
    assert len(result.claims) == len(load_claims(REPO / "claims" / "ant.toml"))
    for r in result.claims:
        assert r.verdict != "not testable", (r.claim.id, r.why)
        assert r.seeds_a[0] == 2 * len(r.claim.strata), r.claim.id
        assert r.effect == r.effect, (r.claim.id, r.why)  # a number, not NaN: every claim evaluated
    distance = next(r for r in result.claims if r.claim.id == "ramp-fa-moves-further-ramp-20")
    assert set(distance.endpoints) == {"distance_last25"}
    table = (tmp_path / "report" / "claims.md").read_text()
    assert "distance_last25" in table and "eval_at_2000000" in table
    summary = (tmp_path / "report" / "summary.md").read_text()
    assert "dist " in summary and ("timed out" in summary or "fell" in summary)
