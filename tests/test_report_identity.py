"""A faster report writes the same bytes: the example database's report, claims included, drawn with
fa's own code paths and with the reference ones they replaced, file by file."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest

from fa_cli.report import build_report

from conftest import REPO


def _hashes(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


def test_the_report_redraws_byte_identical_with_the_reference_holm(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from statsmodels.stats.multitest import multipletests

    from fa_cli.report import claims

    db = tmp_path / "example.sqlite"
    shutil.copy(REPO / "runs.sqlite.example", db)
    claims_file = REPO / "claims" / "lunarlander.toml"
    fast = build_report(str(db), tmp_path / "fast", claims_file=claims_file)
    monkeypatch.setattr(claims, "holm_adjusted", lambda ps: multipletests(ps, alpha=0.05, method="holm")[1])
    build_report(str(db), tmp_path / "reference", claims_file=claims_file)
    got, expected = _hashes(tmp_path / "fast"), _hashes(tmp_path / "reference")
    assert fast.claims and {"claims.md", "claims.json", "index.md", "summary.json"} <= set(got)
    assert got == expected


def test_added_seeds_keep_the_first_runs_verdicts_in_view(tmp_path: Path) -> None:
    """Seeds planned for the example's conditions (not run yet) make every claim wait for them, and
    claims.md shows the first run's verdicts, the same as before they were planned, beside."""
    import fa_cli

    db = tmp_path / "example.sqlite"
    shutil.copy(REPO / "runs.sqlite.example", db)
    claims_file = REPO / "claims" / "lunarlander.toml"
    before = build_report(str(db), tmp_path / "before", claims_file=claims_file)
    fa_cli.plan(str(REPO / "jobs" / "example.toml"), db=str(db), seeds=5, dry_run=False)
    after = build_report(str(db), tmp_path / "after", claims_file=claims_file)
    testable = [r for r in before.claims if r.verdict != "not testable"]
    assert testable and all(r.first_seeds is None for r in before.claims)
    for old, new in zip(before.claims, after.claims, strict=True):
        assert new.first_seeds is not None and new.first_seeds.adjusted == old.adjusted, new.claim.id
        assert (new.first_seeds.effect, new.first_seeds.low) == pytest.approx((old.effect, old.low), nan_ok=True)
    assert all(r.adjusted in ("inconclusive", "not testable") for r in after.claims)  # 3 of 5 seeds done
    from fa_cli.report.claims import tally

    head = ", ".join(f"{n} {v}" for v, n in tally(before.claims)["headline"].items())
    assert f"On seeds 0-2 alone (the first run's, before seeds were added for its inconclusive claims): {head}" in (
        tmp_path / "after" / "claims.md").read_text()
