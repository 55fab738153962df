"""``fa plan --resolve``: exactly the seeds an inconclusive claim needs at 80% power, planned once."""

from __future__ import annotations

import shutil
from pathlib import Path

from sqlalchemy import select
from typer.testing import CliRunner

from fa_cli.cli import app
from fa_cli.config import JobConfig
from fa_cli.report.resolve import resolve
from fa_cli.db.engine import Job, open_store

from conftest import REPO

CLAIMS = """
[defaults]
env = "LunarLanderContinuous-v3"
frame_stack = 4

[[claim]]
id = "decided"
paper = "Frame Attention above PPO under uniform noise (decided at 3 seeds on the example)"
test = "better"
a = { arch = "frame_attention", noise = "uniform-20" }
b = { arch = "mlp", noise = "uniform-20" }

[[claim]]
id = "open"
paper = "above, by less than 60 points (its interval crosses 60 at 3 seeds)"
test = "slightly_better"
margin = 60
a = { arch = "frame_attention", noise = "uniform-20" }
b = { arch = "mlp", noise = "uniform-20" }
"""


def test_resolve_plans_exactly_the_needed_seeds_once(tmp_path: Path) -> None:
    db = tmp_path / "runs.sqlite"
    shutil.copy(REPO / "runs.sqlite.example", db)
    claims = tmp_path / "claims.toml"
    claims.write_text(CLAIMS)
    store = open_store(str(db), create=False)
    res = resolve(store, claims, max_seeds=10)
    needed, fits = res.by_claim["open"]
    assert "decided" not in res.by_claim and fits and 3 < needed <= 10
    label = "LunarLanderContinuous-v3|{}|F4|uniform-20"
    assert res.targets == {label.format("frame_attention"): needed, label.format("mlp"): needed}
    assert sorted(j.config.seed for j in res.planned) == sorted(list(range(3, needed)) * 2)

    runner = CliRunner()
    dry = runner.invoke(app, ["plan", "--resolve", str(claims), "--max-seeds", "10", "--dry-run", "--db", str(db)])
    assert dry.exit_code == 0, dry.output
    assert "would add" in dry.output and "CPU-hours" in dry.output
    with store.read() as conn:
        assert conn.execute(select(Job.id)).all().__len__() == 12  # a dry run writes nothing
    too_few = runner.invoke(app, ["plan", "--resolve", str(claims), "--max-seeds", "3", "--dry-run", "--db", str(db)])
    assert too_few.exit_code == 0 and f"need more (left alone): open ({needed})" in " ".join(too_few.output.split())
    done = runner.invoke(app, ["plan", "--resolve", str(claims), "--max-seeds", "10", "--db", str(db)])
    assert done.exit_code == 0, done.output
    with store.read() as conn:
        rows = conn.execute(select(Job.arch, Job.seed, Job.status, Job.config).where(Job.noise_dims == 20)).all()
    assert sorted(r.seed for r in rows if r.arch == "mlp") == list(range(needed))
    new = [r for r in rows if r.seed >= 3]
    assert all(r.status == "queued" for r in new) and len(new) == 2 * (needed - 3)
    old = next(r for r in rows if r.seed == 0 and r.arch == "mlp")
    twin = next(r for r in new if r.arch == "mlp")
    def resolved(config: dict) -> dict:  # as fa reads a stored config: fields added later at their defaults
        return {k: v for k, v in JobConfig.from_dict(config).to_dict().items() if k != "seed"}

    assert resolved(twin.config) == resolved(old.config)
    # The target was fixed from the table at 3 seeds; the new jobs have not run, so nothing more is added:
    # both claims wait for the seeds already planned.
    again = runner.invoke(app, ["plan", "--resolve", str(claims), "--max-seeds", "10", "--db", str(db)])
    assert again.exit_code == 0 and "2 wait for seeds already planned" in " ".join(again.output.split())
    with store.read() as conn:
        assert len(conn.execute(select(Job.id)).all()) == 12 + 2 * (needed - 3)
