"""What `fa report` and `fa status` print, asserted whole, at 80 and 120 columns on a terminal and
as plain text through a pipe, on a copy of the committed example database (runs.sqlite.example)."""

from __future__ import annotations

import dataclasses
import io
import json
import re
import shutil
from pathlib import Path

import pytest
from rich.console import Console

import fa_cli
from fa_cli.cli.display import print_report, print_status
from fa_cli.db.engine import open_store
from fa_cli.queue import claim, heartbeat
from fa_cli.watch.status import collect_status, compact_condition

from conftest import REPO, run_fa, write_spec


def terminal(width: int) -> Console:
    return Console(file=io.StringIO(), width=width, force_terminal=True, color_system=None)


@pytest.fixture(scope="module")
def example(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    folder = tmp_path_factory.mktemp("example")
    db = folder / "runs.sqlite"
    shutil.copy(REPO / "runs.sqlite.example", db)
    result = fa_cli.report(str(db), folder / "report", claims_file=REPO / "claims" / "lunarlander.toml")
    return db, result


def _report_text(result: object, width: int) -> str:
    console = terminal(width)
    # The names the tmp folder gave, as a user's `fa report` in a folder with runs.sqlite would show them.
    print_report(dataclasses.replace(result, db="sqlite:///runs.sqlite", out_dir=Path("reports")), console)  # type: ignore[type-var]
    return console.file.getvalue()


REPORT_80 = """\
                      fa report: sqlite:///runs.sqlite                      
                                                                            
  condition              seeds     final ± std            95% CI   P(>mlp)  
 ────────────────────────────────────────────────────────────────────────── 
  LL F4 clean mlp        3/3      197.5 ± 36.1    [107.9, 287.2]            
  LL F4 clean fa         3/3       92.2 ± 38.6     [-3.8, 188.1]      0.00  
  LL F4 uniform-20 mlp   3/3     -109.1 ± 20.4   [-159.8, -58.5]            
  LL F4 uniform-20 fa    3/3      -53.9 ± 30.5    [-129.6, 21.8]      1.00  
                                                                            
                       written to reports/ (index.md)                       
behaviour, AUC and P(>mlp)'s intervals: reports/summary.md
not drawn: stack_sweep (no architecture has clean-observation results at two or 
more frame stacks)
claims, primary endpoint (rule: claims.md)
clean-ppo-above-fa
  effect 134.1 [60.7, 207.4], P(a>b) 1.00 [0.50, 1.00]
  supported (endpoint-sensitive), Holm supported
clean-ppo-lead-slight
  effect 134.1 [60.7, 207.4], P(a>b) 1.00 [0.50, 1.00]
  contradicted (endpoint-sensitive), Holm contradicted
fa-beats-ppo-uniform-20
  effect 39.7 [3.6, 75.8], P(a>b) 1.00 [0.50, 1.00]
  supported (endpoint-sensitive), Holm supported
fa-not-worse-than-ppo-uniform-20
  effect 39.7 [3.6, 75.8], P(a>b) 1.00 [0.50, 1.00]
  supported, Holm supported
fa-learns-faster-uniform-20
  effect 28.9 [16.5, 41.4], P(a>b) 1.00 [0.50, 1.00]
  supported, Holm supported
real-queries-avoid-noise-uniform-20
  effect 0.049 [0.040, 0.059]
  contradicted, Holm contradicted
headline (Holm, endpoint-sensitive left out): 2 supported, 1 contradicted, 0 
inconclusive; 3 endpoint-sensitive; pooled apart
79 claim(s) compare conditions this database never ran: not testable (see 
claims.md)
"""
REPORT_120 = """\
                                 fa report: sqlite:///runs.sqlite                                 
┏━━━━━━━━━━━━━━━━━━━━━━┳━━━━━━━┳━━━━━━━━━━━━━━━━━━┳━━━━━━━━━━━━━━━━━┳━━━━━━━━┳━━━━━━━━━━━━━━━━━━━┓
┃ Condition            ┃ Seeds ┃ Final mean ± std ┃   Mean [95% CI] ┃    AUC ┃  P(>mlp) [95% CI] ┃
┡━━━━━━━━━━━━━━━━━━━━━━╇━━━━━━━╇━━━━━━━━━━━━━━━━━━╇━━━━━━━━━━━━━━━━━╇━━━━━━━━╇━━━━━━━━━━━━━━━━━━━┩
│ LL F4 clean mlp      │ 3/3   │     197.5 ± 36.1 │  [107.9, 287.2] │   20.7 │                   │
│ LL F4 clean fa       │ 3/3   │      92.2 ± 38.6 │   [-3.8, 188.1] │  -58.0 │ 0.00 [0.00, 0.50] │
│ LL F4 uniform-20 mlp │ 3/3   │    -109.1 ± 20.4 │ [-159.8, -58.5] │ -122.5 │                   │
│ LL F4 uniform-20 fa  │ 3/3   │     -53.9 ± 30.5 │  [-129.6, 21.8] │  -93.5 │ 1.00 [0.50, 1.00] │
└──────────────────────┴───────┴──────────────────┴─────────────────┴────────┴───────────────────┘
                                  written to reports/ (index.md)                                  
behaviour: reports/summary.md
not drawn: stack_sweep (no architecture has clean-observation results at two or more frame stacks)
claims, primary endpoint (rule: claims.md)
clean-ppo-above-fa
  effect 134.1 [60.7, 207.4], P(a>b) 1.00 [0.50, 1.00]
  supported (endpoint-sensitive), Holm supported
clean-ppo-lead-slight
  effect 134.1 [60.7, 207.4], P(a>b) 1.00 [0.50, 1.00]
  contradicted (endpoint-sensitive), Holm contradicted
fa-beats-ppo-uniform-20
  effect 39.7 [3.6, 75.8], P(a>b) 1.00 [0.50, 1.00]
  supported (endpoint-sensitive), Holm supported
fa-not-worse-than-ppo-uniform-20
  effect 39.7 [3.6, 75.8], P(a>b) 1.00 [0.50, 1.00]
  supported, Holm supported
fa-learns-faster-uniform-20
  effect 28.9 [16.5, 41.4], P(a>b) 1.00 [0.50, 1.00]
  supported, Holm supported
real-queries-avoid-noise-uniform-20
  effect 0.049 [0.040, 0.059]
  contradicted, Holm contradicted
headline (Holm, endpoint-sensitive left out): 2 supported, 1 contradicted, 0 inconclusive; 3 endpoint-sensitive; pooled 
apart
79 claim(s) compare conditions this database never ran: not testable (see claims.md)
"""


def test_report_summary_at_80_columns_is_compact(example) -> None:
    assert _report_text(example[1], 80) == REPORT_80


def test_report_summary_at_120_columns_is_wide(example) -> None:
    assert _report_text(example[1], 120) == REPORT_120


def test_report_summary_no_line_over_the_width_and_no_number_cut(example) -> None:
    for width in (80, 100, 120, 200):
        text = _report_text(example[1], width)
        assert max(map(len, text.splitlines())) <= width and "…" not in text, width
    assert "Behaviour" in _report_text(example[1], 200) and "fuel 220.0" in _report_text(example[1], 200)


def test_piped_report_is_plain_text_and_json(example, tmp_path: Path) -> None:
    db, _ = example
    claims = str(REPO / "claims" / "lunarlander.toml")
    piped = run_fa("report", "--db", str(db), "--out", str(tmp_path / "r"), "--claims", claims)
    assert piped.returncode == 0, piped.stderr
    lines = piped.stdout.splitlines()
    assert not set("┏━┃│└╇…") & set(piped.stdout)
    assert lines[1].split() == ["condition", "seeds", "final", "mean", "±", "std", "mean", "[95%", "CI]", "AUC",
                                "P(>mlp)", "behaviour", "flags"]
    assert lines[2].startswith("LunarLanderContinuous-v3|mlp|F4|clean  ") and "fuel 220.0" in lines[2]
    assert "fa-beats-ppo-uniform-20  " in piped.stdout and "fa-learns-faster-uniform-20  " in piped.stdout
    as_json = run_fa("report", "--db", str(db), "--out", str(tmp_path / "j"), "--claims", claims, "--json")
    assert as_json.returncode == 0, as_json.stderr
    payload = json.loads(as_json.stdout)
    assert payload["index"] == str(tmp_path / "j" / "index.md")
    assert [c["condition"] for c in payload["conditions"]][:2] == ["LunarLanderContinuous-v3|mlp|F4|clean",
                                                                   "LunarLanderContinuous-v3|frame_attention|F4|clean"]
    assert {c["id"]: c["verdict"] for c in payload["claims"]}["fa-beats-ppo-uniform-20"] == "supported"


# --- fa status ------------------------------------------------------------------------------


OWNER = "far-host/4242:1700000000"  # another machine's worker: never presumed dead from here


@pytest.fixture
def running(tmp_path: Path) -> Path:
    """The example database with one more job planned, claimed and 1,024 steps in (a real claim and heartbeat)."""
    db = tmp_path / "runs.sqlite"
    shutil.copy(REPO / "runs.sqlite.example", db)
    spec = write_spec(tmp_path / "spec.toml", arch='"frame_attention"', stack=4,
                      noise='{ type = "uniform", dims = 20 }', timesteps=100_000)
    assert run_fa("plan", str(spec), "--db", str(db)).returncode == 0
    store = open_store(str(db), create=False, upgrade=True)
    job = claim(store, OWNER)
    assert job is not None and job.id == 13
    heartbeat(store, job, steps_done=1024, steps_per_second=512.0)
    store.dispose()
    return db


def _status_text(db: Path, width: int) -> str:
    console = terminal(width)
    print_status(collect_status(open_store(str(db), create=False)), console)
    return re.sub(r"\d+s ago", "Ns ago", console.file.getvalue())


STATUS_80 = """\
queue ━━━━━━━━━━━━━━━━━━━   96.9% of 3.2M steps
jobs: 12 done, 1 running, 0 queued, 0 failed of 13; ETA 3m15s (1 worker)
                            jobs by phase                            
                                                                     
  phase                queued   running   done   failed   cancelled  
 ─────────────────────────────────────────────────────────────────── 
  example-clean             0         0      6        0           0  
  example-uniform-20        0         0      6        0           0  
  tiny                      0         1      0        0           0  
  total                     0         1     12        0           0  
                                                                     
                                    running                                     
                                                                                
  job   run                   seed       progress   steps/s   eval   heartbeat  
 ────────────────────────────────────────────────────────────────────────────── 
  13    LL F4 uniform-20 fa      0   1% of 100.1k       512      -   Ns ago     
                                                                                
"""

STATUS_120 = """\
queue ━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━╸   96.9% of 3.2M steps
jobs: 12 done, 1 running, 0 queued, 0 failed of 13; ETA 3m15s (1 worker)
                            jobs by phase                            
┏━━━━━━━━━━━━━━━━━━━━┳━━━━━━━━┳━━━━━━━━━┳━━━━━━┳━━━━━━━━┳━━━━━━━━━━━┓
┃ phase              ┃ queued ┃ running ┃ done ┃ failed ┃ cancelled ┃
┡━━━━━━━━━━━━━━━━━━━━╇━━━━━━━━╇━━━━━━━━━╇━━━━━━╇━━━━━━━━╇━━━━━━━━━━━┩
│ example-clean      │      0 │       0 │    6 │      0 │         0 │
│ example-uniform-20 │      0 │       0 │    6 │      0 │         0 │
│ tiny               │      0 │       1 │    0 │      0 │         0 │
│ total              │      0 │       1 │   12 │      0 │         0 │
└────────────────────┴────────┴─────────┴──────┴────────┴───────────┘
                                                        running                                                         
┏━━━━━┳━━━━━━━━━━━━━━━━━━━━━┳━━━━━━┳━━━━━━━━━━━━━━━━━━━━┳━━━━━━━━━┳━━━━━━━━━━━┳━━━━━━━━━┳━━━━━━━━━━━━━━━━━━┳━━━━━━━━━━━┓
┃ job ┃ run                 ┃ seed ┃           progress ┃ steps/s ┃ last eval ┃ attempt ┃ lease holder     ┃ heartbeat ┃
┡━━━━━╇━━━━━━━━━━━━━━━━━━━━━╇━━━━━━╇━━━━━━━━━━━━━━━━━━━━╇━━━━━━━━━╇━━━━━━━━━━━╇━━━━━━━━━╇━━━━━━━━━━━━━━━━━━╇━━━━━━━━━━━┩
│ 13  │ LL F4 uniform-20 fa │    0 │ 1,024/100,096 (1%) │     512 │         - │     1/3 │ far-host/4242:17 │ Ns ago    │
│     │                     │      │                    │         │           │         │ 00000000         │           │
└─────┴─────────────────────┴──────┴────────────────────┴─────────┴───────────┴─────────┴──────────────────┴───────────┘
"""


def test_status_at_80_and_120_columns(running: Path) -> None:
    assert _status_text(running, 80) == STATUS_80
    assert _status_text(running, 120) == STATUS_120


def test_piped_status_is_plain_text(running: Path) -> None:
    piped = run_fa("status", "--db", str(running))
    assert piped.returncode == 0, piped.stderr
    assert not set("┏━┃│└╇…") & set(piped.stdout)
    row = [line for line in piped.stdout.splitlines() if line.startswith("13 ")]
    assert len(row) == 1 and "LunarLanderContinuous-v3|frame_attention|F4|uniform-20" in row[0] and "1,024/100,096 (1%)" in row[0]


def test_compact_labels_stay_distinct() -> None:
    labels = {compact_condition(f"{env}|{arch}|F{f}|{noise}")
              for env in ("LunarLanderContinuous-v3", "AntBulletEnv-v0")
              for arch in ("mlp", "frame_attention", "feature_attention", "selective_attention", "hard_gated_attention")
              for f in (1, 4) for noise in ("clean", "uniform-10", "uniform-20", "ramp-8-corrupt")}
    assert len(labels) == 2 * 5 * 2 * 4
    assert compact_condition("LunarLanderContinuous-v3|frame_attention|F4|uniform-20") == "LL F4 uniform-20 fa"
