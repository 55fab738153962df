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
