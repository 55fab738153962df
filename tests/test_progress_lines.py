"""Every command that can take more than a few seconds says what it is doing: one line per stage on
stderr when it is not a terminal (rich's progress on one), told by the library through its
``progress`` callback (fa_cli/stages.py); stdout keeps only the result."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

import fa_cli
from fa_cli.checkpoints.storage import prune_checkpoints
from fa_cli.db.backup import backup_sqlite
from fa_cli.db.engine import open_store
from fa_cli.watch.tensorboard import export

from conftest import REPO, run_fa

STAMP = re.compile(r"^\d\d:\d\d:\d\d ")


@pytest.fixture
def example(tmp_path: Path) -> Path:
    db = tmp_path / "runs.sqlite"
    shutil.copy(REPO / "runs.sqlite.example", db)
    return db


def stages(stderr: str) -> list[str]:
    lines = stderr.splitlines()
    assert all(STAMP.match(line) or line.startswith("notice: ") for line in lines), stderr
    return [STAMP.sub("", line) for line in lines]


def test_each_long_command_prints_its_stages_on_stderr(example: Path, tmp_path: Path) -> None:
    db = str(example)
    report = run_fa("report", "--db", db, "--out", str(tmp_path / "r"))
    assert report.returncode == 0, report.stderr
    assert stages(report.stderr) == ["report: reading the database", "report: statistics", "report: drawing figures",
                                     "report: writing tables"]
    board = run_fa("tensorboard", "--db", db, "--out", str(tmp_path / "tb"))
    assert stages(board.stderr) == ["tensorboard: writing event files", "tensorboard: writing event files: 12 of 12"]
    video = run_fa("render-policy", "1", "--db", db, "--out", str(tmp_path / "v.mp4"), "--max-steps", "20")
    assert video.returncode == 0, video.stderr
    assert stages(video.stderr) == [
        "render-policy: importing torch and SB3", "render-policy: loading the policy and its env stack",
        "render-policy: episode 1/1", "render-policy: episode 1/1: 20 of 20", "render-policy: finishing the MP4",
        "notice: 1 episode(s) cut at max_steps=20: their returns are partial", "render-policy: finishing the MP4: 20 of 20",
    ]
    prune = run_fa("prune", "--db", db)
    assert stages(prune.stderr) == ["prune: finding the done jobs' checkpoints", "prune: deleting 8 checkpoint(s)",
                                    "prune: compacting the file (VACUUM)"]
    backup = run_fa("backup", str(tmp_path / "copy.sqlite"), "--db", db)
    assert stages(backup.stderr) == ["backup: copying (VACUUM INTO)", "backup: checking the copy (quick_check)"]
    upgrade = run_fa("upgrade", "--db", db)
    assert stages(upgrade.stderr) == ["upgrade: upgrading the schema (after a backup copy on SQLite)"]
    for done in (report, board, video, prune, backup, upgrade):
        assert done.returncode == 0 and not STAMP.search(done.stdout), done.stdout


def test_the_library_tells_its_callback(example: Path, tmp_path: Path) -> None:
    told: list[tuple[str, int | None, int | None]] = []

    def progress(stage: str, done: int | None, total: int | None) -> None:
        told.append((stage, done, total))

    store = open_store(str(example), create=False, upgrade=True)
    export(store, tmp_path / "tb", only=["seed=0"], progress=progress)
    assert told == [("writing event files", i, 4) for i in range(5)]
    told.clear()
    backup_sqlite(store, tmp_path / "copy.sqlite", progress=progress)
    assert [t[0] for t in told] == ["copying (VACUUM INTO)", "checking the copy (quick_check)"]
    told.clear()
    prune_checkpoints(store, dry_run=True, progress=progress)
    assert [t[0] for t in told] == ["finding the done jobs' checkpoints"]  # a dry run deletes nothing
    told.clear()
    fa_cli.report(str(example), tmp_path / "r", progress=progress)
    assert [t[0] for t in told] == ["reading the database", "statistics", "drawing figures", "writing tables"]
