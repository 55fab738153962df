"""`fa tensorboard`'s event files hold, scalar for scalar, what they held before the export wrote
one event per step with its own record writer (torch's FileWriter wrote one event per point):
digests of every run's scalars and hparams, read back with TensorBoard's reader, against those
the earlier export gave on the same database (a copy of runs.sqlite.example)."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams import plugin_data_pb2

from conftest import REPO, run_fa

# Written by the export as it was (torch's FileWriter, one event per point) on runs.sqlite.example.
BEFORE = {
    "example-clean/LunarLander_frame_attention_F4_clean_s0_job4":
        "2b513ec8ed42d9e6667599aaeb740241ff102343871f135236d27f8c894bf4fd",
    "example-clean/LunarLander_frame_attention_F4_clean_s1_job5":
        "271519ae7e3ed8d327c49788b43ebbee5df2c5a79253db4be048231b857c1e3c",
    "example-clean/LunarLander_frame_attention_F4_clean_s2_job6":
        "a02f041979a54ea890fe500db27e996acf92e33d0439a27d0a298b5ecbaa9ca8",
    "example-clean/LunarLander_mlp_F4_clean_s0_job1":
        "49dc80303eeef9bf81cc967d259e173caf1649bdcef605ebc466220d372b45d3",
    "example-clean/LunarLander_mlp_F4_clean_s1_job2":
        "d88420a901d9c62c97f25d9243e3bb06275a2d0598fdf705486c4adb84472c72",
    "example-clean/LunarLander_mlp_F4_clean_s2_job3":
        "801693088657935a0047afe8a1549a991c964e9599efa3efd5c47a777dc8e93f",
    "example-uniform-20/LunarLander_frame_attention_F4_uniform-20_s0_job10":
        "406aae8fbfc3dd61a4f939431e10d022926c5dece2f61546d41bc6735163c995",
    "example-uniform-20/LunarLander_frame_attention_F4_uniform-20_s1_job11":
        "5840e35ddb2b1dac9d58611f8f73bb1564700a420a6ab4d2b48e2d5bde9a17ee",
    "example-uniform-20/LunarLander_frame_attention_F4_uniform-20_s2_job12":
        "091d267cc3c53f5b60a0b0daace185f4cbfa812180ee3b0b2bf8ef55434fb94f",
    "example-uniform-20/LunarLander_mlp_F4_uniform-20_s0_job7":
        "c3f19f8b4430200567add5b1af7a16e2e823ca7714c436c9eca949b2a50844f9",
    "example-uniform-20/LunarLander_mlp_F4_uniform-20_s1_job8":
        "5347931e310f378d4c41466c1b80d5eabf6caf207b9bcb46a5e389759bb146e0",
    "example-uniform-20/LunarLander_mlp_F4_uniform-20_s2_job9":
        "747d4c846c7601945393f7d4e06c79d66e5f326008cc281e9534af68efacca8f"
}


def digests(out: Path) -> dict[str, str]:
    """Per run: sha256 over each tag's (step, value) pairs, tags in order, and the hparams (name, start, values)."""
    result = {}
    for folder in sorted(p for p in out.rglob("*_job*") if p.is_dir()):
        accumulator = EventAccumulator(str(folder), size_guidance={"scalars": 0, "tensors": 0}, purge_orphaned_data=False)
        accumulator.Reload()
        digest = hashlib.sha256()
        for tag in sorted(accumulator.Tags()["scalars"]):
            digest.update(tag.encode())
            digest.update(np.array([(e.step, e.value) for e in accumulator.Scalars(tag)], dtype=np.float64).tobytes())
        content = accumulator.SummaryMetadata("_hparams_/session_start_info").plugin_data.content
        start = plugin_data_pb2.HParamsPluginData.FromString(content).session_start_info
        # A protobuf map serializes in no fixed order: compare its entries, not its bytes.
        hparams = sorted((k, str(getattr(v, v.WhichOneof("kind")))) for k, v in start.hparams.items())
        digest.update(json.dumps([start.group_name, start.start_time_secs, hparams]).encode())
        result[str(folder.relative_to(out))] = digest.hexdigest()
    return result


def test_the_event_scalars_are_those_the_export_wrote_before(tmp_path: Path) -> None:
    db = tmp_path / "runs.sqlite"
    shutil.copy(REPO / "runs.sqlite.example", db)
    out = tmp_path / "tb"
    done = run_fa("tensorboard", "--db", str(db), "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("46,748 new point(s) in 12 of 12 job run(s)")
    assert digests(out) == BEFORE
    again = run_fa("tensorboard", "--db", str(db), "--out", str(out))  # nothing new: nothing written
    assert again.returncode == 0 and again.stdout.startswith("0 new point(s) in 0 of 12 job run(s)"), again.stdout
    assert digests(out) == BEFORE


def test_the_export_imports_no_torch(tmp_path: Path) -> None:
    db = tmp_path / "runs.sqlite"
    shutil.copy(REPO / "runs.sqlite.example", db)
    code = ("import sys\nfrom fa_cli.db.engine import open_store\nfrom fa_cli.watch.tensorboard import export\n"
            f"export(open_store({str(db)!r}, create=False), {str(tmp_path / 'tb')!r}, only=['seed=0'])\n"
            "print([m for m in ('torch', 'matplotlib') if m in sys.modules])")
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
