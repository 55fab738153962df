"""`fa report`'s PPO diagnostics figure on a real tiny run: drawn per env, from the stored values."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from fa_cli.report.diagnostics import DIAGNOSTIC_KEYS, GRADIENT_KEYS, condition_curve, load_diagnostics
from fa_cli.report import build_report
from fa_cli.db.engine import open_store
from fa_cli.db.models import Metric

from conftest import run_fa
from test_tensorboard import LUNAR, plan

pytestmark = pytest.mark.slow  # fa work on six jobs


def test_report_draws_ppo_diagnostics_per_env_as_the_mean_over_seeds(tmp_path: Path, sqlite_url: str) -> None:
    db = sqlite_url
    plan(tmp_path, db, seeds="[0, 1]", timesteps=1024)  # 4 updates of 256 steps per seed
    trained = run_fa("work", "--db", db, "--workers", "2", "--exit-when-empty")
    assert trained.returncode == 0, trained.stdout + trained.stderr
    result = build_report(db, tmp_path / "report")
    name = f"diagnostics_{LUNAR}"
    png, svg = result.figures[name]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and "<svg" in svg.read_text()[:2000]
    assert f"({name}.png)" in result.index.read_text() and "approximate KL" in result.index.read_text()
    assert name not in result.skipped
    # The per-module gradient norms after the global clip, and its factor, are rows of their own (log scale).
    drawn = svg.read_text()
    for key, title in {**DIAGNOSTIC_KEYS, **GRADIENT_KEYS}.items():
        if key != "grad/extractor_norm_clipped":  # mlp has no extractor weights; this spec trains mlp only
            assert f"<!-- {title} -->" in drawn.replace("&#39;", "'") and f"<!-- ({key}) -->" in drawn, key

    # The curves are the seeds' mean, update by update, of what the worker stored.
    store = open_store(db, create=False)
    with store.read() as conn:
        rows = conn.execute(select(Metric.job_id, Metric.data).where(Metric.kind == "ppo").order_by(Metric.id)).all()
    stored: dict[int, dict[str, list[tuple[int, float]]]] = {}
    for job_id, data in rows:
        for key in DIAGNOSTIC_KEYS:
            stored.setdefault(job_id, {}).setdefault(key, []).extend(zip(data["t"], data["keys"][key]))
    loaded = load_diagnostics(store, [1, 2])
    for key in DIAGNOSTIC_KEYS:
        grid, mean, low, high = condition_curve([loaded[1][key], loaded[2][key]])
        assert list(grid) == [256, 512, 768, 1024]
        expected = [np.mean([dict(stored[j][key])[t] for j in (1, 2)]) for t in (256, 512, 768, 1024)]
        assert np.allclose(mean, expected) and np.all(low <= mean + 1e-12) and np.all(high >= mean - 1e-12)
