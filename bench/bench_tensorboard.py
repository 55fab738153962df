"""How long `fa tensorboard` takes to export a whole database from scratch, and where the time goes.

The database is copied to a temporary folder first (the original is never opened). One export
runs in a fresh interpreter per round, as `fa tensorboard` would, timing its imports apart from
the export; with ``--profile`` one more round runs under cProfile and the functions with the most
time of their own are listed (for results/lunarlander.sqlite before one event per step: torch's
import, FileWriter's queue locks and one Summary per point; after: tensorboard's pure-Python CRC).

    .venv/bin/python bench/bench_tensorboard.py --db results/lunarlander.sqlite [--rounds 3] [--profile] [--json out.json]
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from common import PYTHON, load_average, log, median  # noqa: E402

ROUND = """
import json, sys, time
started = time.perf_counter()
from fa_cli.db.engine import open_store
from fa_cli.watch.tensorboard import export
imported = time.perf_counter()
result = export(open_store(sys.argv[1], create=False), sys.argv[2])
done = time.perf_counter()
print(json.dumps({"points": result.points, "runs": len(result.runs), "imports_s": imported - started,
                  "export_s": done - imported, "torch": "torch" in sys.modules}))
"""

PROFILED = """
import cProfile, pstats, sys
from fa_cli.db.engine import open_store
from fa_cli.watch.tensorboard import export
profile = cProfile.Profile()
profile.enable()
export(open_store(sys.argv[1], create=False), sys.argv[2])
profile.disable()
pstats.Stats(profile).sort_stats("tottime").print_stats(12)
"""


def run(db: Path, rounds: int, profile: bool) -> dict[str, Any]:
    out: dict[str, Any] = {"machine": common.machine(), "database": str(db), "rounds": []}
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "copy.sqlite"
        shutil.copy(db, copy)
        for r in range(rounds):
            target = Path(tmp) / f"tb{r}"
            done = subprocess.run([PYTHON, "-c", ROUND, str(copy), str(target)], capture_output=True, text=True, check=True)
            row = json.loads(done.stdout.strip().splitlines()[-1]) | {"load_1m": round(load_average()[0], 2)}
            out["rounds"].append(row)
            log(f"round {r + 1}/{rounds}: {row}")
            shutil.rmtree(target)
        if profile:
            done = subprocess.run([PYTHON, "-c", PROFILED, str(copy), str(Path(tmp) / "tbp")], capture_output=True,
                                  text=True, check=True)
            out["profile"] = done.stdout
    rows = out["rounds"]
    out["export_s_median"] = round(median([r["export_s"] for r in rows]), 2)
    out["imports_s_median"] = round(median([r["imports_s"] for r in rows]), 2)
    out["points"] = rows[0]["points"]
    return out


def markdown(result: dict[str, Any]) -> str:
    loads = [r["load_1m"] for r in result["rounds"]]
    text = (f"| database | points | export, median of {len(result['rounds'])} | imports | points/s | load (1 min) |\n"
            "|---|---:|---:|---:|---:|---|\n"
            f"| `{result['database']}` | {result['points']:,} | {result['export_s_median']:.1f} s "
            f"| {result['imports_s_median']:.2f} s | {result['points'] / result['export_s_median']:,.0f} "
            f"| {min(loads):.1f}-{max(loads):.1f} |")
    return text + ("\n\n```\n" + result["profile"] + "```" if "profile" in result else "")


if __name__ == "__main__":
    parser = common.bench_parser()
    parser.add_argument("--db", type=Path, required=True)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    common.run_and_report(args, lambda: run(args.db, 1 if args.quick else args.rounds, args.profile), markdown)
