"""The benches' reporting: bench_arch's interval for a median of rounds, and bench/run_all.py
rewriting BENCHMARKS.md from the JSON results without losing what was written by hand."""

from __future__ import annotations

import math
import sys
from collections import Counter
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

import bench_arch  # noqa: E402
import run_all  # noqa: E402


def test_the_interval_for_a_median_is_the_binomial_order_statistics() -> None:
    assert bench_arch.median_interval([float(v) for v in range(20, 0, -1)]) == (6.0, 15.0)
    assert bench_arch.median_interval([float(v) for v in range(1, 11)]) == (2.0, 9.0)
    assert bench_arch.median_interval([1.0, 2.0, 3.0, 4.0, 5.0]) is None  # no 95% interval from 5 rounds
    for n in range(6, 41):
        low, _ = bench_arch.median_interval([float(v) for v in range(1, n + 1)])
        k = int(low)

        def coverage(k: int) -> float:  # P(x_(k) <= median <= x_(n+1-k)) = 1 - 2 P(Binomial(n, 1/2) < k)
            return 1 - 2 * sum(math.comb(n, i) for i in range(k)) / 2**n

        assert coverage(k) >= 0.95 > coverage(k + 1), n


OLD = """# Benchmarks

Written by the last run on 2026-12-14.

## The machine

- CPU: the old VM
- Re-run (issue 15) by hand with `bench/bench_arch.py --baseline ...` on an AMD VM:
  the first table of section 1 is from it.
- Re-run later with `.venv/bin/python bench/run_all.py --only floor` on 2026-12-14.

## Targets

| target | wanted | measured | |
|---|---|---|---|
| planning 10,000 jobs (SQLite) | < 2 s | 0.97 s | **met** |
| `fa status`, Python's start included | < 1 s | 0.63 s | **met** |

## 1. The floor

The last run's table.

### Quiet cores, an AMD VM: measured on its own

A table written by hand.

## 1b. Start-up, measured on its own

A section no benchmark writes.

## 2. Overhead

The last run's overhead.
"""

NEW = """# Benchmarks

Written by this run on 2026-12-18.

## The machine

- CPU: this VM
- Mode: full

## Targets

| target | wanted | measured | |
|---|---|---|---|
| planning 10,000 jobs (SQLite) | < 2 s | 0.50 s | **met** |

## 1. The floor

This run's table.

## 2. Overhead

This run's overhead.

## Elsewhere

- bench_report.py
"""

MERGED = """# Benchmarks

Written by this run on 2026-12-18.

## The machine

- CPU: this VM
- Mode: full
- Re-run (issue 15) by hand with `bench/bench_arch.py --baseline ...` on an AMD VM:
  the first table of section 1 is from it.

## Targets

| target | wanted | measured | |
|---|---|---|---|
| planning 10,000 jobs (SQLite) | < 2 s | 0.50 s | **met** |
| `fa status`, Python's start included | < 1 s | 0.63 s | **met** |

## 1. The floor

This run's table.

### Quiet cores, an AMD VM: measured on its own

A table written by hand.

## 1b. Start-up, measured on its own

A section no benchmark writes.

## 2. Overhead

This run's overhead.

## Elsewhere

- bench_report.py
"""


def test_the_new_figures_replace_the_old_and_what_was_written_by_hand_stays_in_its_place() -> None:
    assert run_all.keep_written_by_hand(OLD, NEW) == MERGED


def test_rewriting_twice_adds_nothing() -> None:
    assert run_all.keep_written_by_hand(MERGED, NEW) == MERGED


def test_the_repositorys_benchmarks_lose_no_heading_or_target_when_rewritten_from_its_results() -> None:
    old = (REPO / "BENCHMARKS.md").read_text()
    new = run_all.write_markdown(REPO / "bench" / "results")
    merged = run_all.keep_written_by_hand(old, new)

    def headings(text: str) -> list[str]:
        return [line for line in text.splitlines() if line.startswith(("## ", "### "))]

    counts = {text: Counter(headings(text)) for text in (old, new, merged)}
    assert counts[merged] == counts[old] | counts[new]  # each as often as in the one that has it more often
    targets = [run_all._first_cell(row) for title, lines in run_all._blocks(old.splitlines(), "## ")
               if title == "## Targets" for row in lines if row.startswith("| ")]
    assert targets and all(f"| {cell} |" in merged for cell in targets)
    assert new.splitlines()[2] in merged  # this run's "Written by" line


def test_a_partial_run_rewrites_its_own_sections_and_leaves_the_rest_as_it_was() -> None:
    old = (REPO / "BENCHMARKS.md").read_text()
    new = run_all.write_markdown(REPO / "bench" / "results", ("queue",))
    merged = run_all.keep_written_by_hand(old, new)
    before, written, after = (dict(run_all._blocks(text.splitlines(), "## ")) for text in (old, new, merged))
    queue = "## 4. Queue: planning, claims, status and report"
    assert set(written) == {"", "## The machine", "## Targets", queue, "## Elsewhere"}
    assert list(after) == list(before)
    for title in before:
        if title not in ("", "## The machine", "## Targets", queue):
            assert after[title] == before[title], title
    assert after[queue] == written[queue]  # the section has nothing written by hand
    queue_rows = [row for row in written["## Targets"] if row.startswith("| ") and not row.startswith("| target")]
    assert queue_rows and all(row in after["## Targets"] for row in queue_rows)
    others = [row for row in before["## Targets"] if row.startswith("| ") and row.split("|")[1] not in
              {r.split("|")[1] for r in queue_rows}]
    assert all(row in after["## Targets"] for row in others)


def test_the_engine_proof_pairs_seeds_and_holds_only_inside_the_seed_spread() -> None:
    import bench_engine_proof
    import scipy.stats

    sb3 = {0: 100.0, 1: 150.0, 2: 200.0, 3: 120.0, 4: 180.0}
    close = {s: v + d for (s, v), d in zip(sb3.items(), (2.0, -3.0, 1.0, -1.0, 2.0), strict=True)}
    result = bench_engine_proof.compare(sb3, close)
    diff = [close[s] - sb3[s] for s in sb3]
    half = scipy.stats.t.ppf(0.975, 4) * scipy.stats.tstd(diff) / 5 ** 0.5
    assert result["mean_difference"] == sum(diff) / 5 and result["spread_sb3"] == 100.0
    assert (result["low"], result["high"]) == pytest.approx((sum(diff) / 5 - half, sum(diff) / 5 + half))
    assert result["holds"] is True
    shifted = {s: v + 60.0 + (s % 2) for s, v in sb3.items()}  # a bias, however tight
    assert bench_engine_proof.compare(sb3, shifted)["holds"] is False
    wild = {s: v + d for (s, v), d in zip(sb3.items(), (150.0, -160.0, 140.0, -150.0, 20.0), strict=True)}
    assert bench_engine_proof.compare(sb3, wild)["holds"] is False  # contains 0, wider than the spread
    assert bench_engine_proof.compare({0: 1.0}, {0: 2.0})["holds"] is None
