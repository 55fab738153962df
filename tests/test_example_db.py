"""The shipped runs.sqlite.example: a real database from jobs/example.toml that `fa report` reads on a fresh clone."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

from fa_cli.report import build_report
from fa_cli.planning.spec import expand_spec
from fa_cli.db.engine import open_store

from conftest import REPO, run_fa

EXAMPLE = REPO / "runs.sqlite.example"


def test_example_database_is_small_and_matches_its_spec(tmp_path: Path) -> None:
    assert EXAMPLE.stat().st_size < 20 * 2**20
    copy = tmp_path / "example.sqlite"
    shutil.copy(EXAMPLE, copy)
    store = open_store(str(copy), create=False)
    from fa_cli.queue import add_jobs, queue_counts

    assert queue_counts(store) == {"done": 12}
    again = add_jobs(store, expand_spec(REPO / "jobs" / "example.toml"), dry_run=True)
    assert sum(again.added.values()) == 0 and sum(again.existing.values()) == 12  # planned from this very spec


def test_fa_report_on_the_example_database(tmp_path: Path) -> None:
    before = hashlib.sha256(EXAMPLE.read_bytes()).hexdigest()
    out = tmp_path / "example"
    result = run_fa("report", "--db", str(EXAMPLE), "--out", str(out))
    assert result.returncode == 0, result.stderr
    for name in ("clean_LunarLanderContinuous-v3", "noise_grid", "ablation"):
        assert (out / f"{name}.png").stat().st_size > 0 and (out / f"{name}.svg").stat().st_size > 0
    assert list(out.glob("attention_*.png"))
    assert "uniform-20" in (out / "summary.md").read_text()
    assert hashlib.sha256(EXAMPLE.read_bytes()).hexdigest() == before  # reading changes nothing
    report = build_report(str(EXAMPLE), tmp_path / "again")
    assert len(report.conditions) == 4 and all(c.done == 3 and c.n_used == 3 for c in report.conditions)
