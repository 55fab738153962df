"""The architecture registry (fa_cli/architectures.py) and a core that does not import torch.

The registry is torch-free and names nets' classes by import path: these tests check that it and
fa_cli.nets.frame_attention agree (classes, defaults, weight counts), that the tables figures and reports still
hold are the registry's values, that the plan-time signatures read from SB3's and torch's sources
equal the imported ones, and that ``fa plan --dry-run`` and ``fa status`` never import torch.
"""

from __future__ import annotations

import inspect
import json
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from sqlalchemy import text
from typer.testing import CliRunner

from fa_cli import architectures
from fa_cli.planning import preflight
from fa_cli.cli import app
from fa_cli.queue import queue_counts
from fa_cli.db.engine import open_store

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()

ATTENTION = [a for a in architectures.ARCHITECTURES.values() if a.has_extractor]


def test_nets_registers_exactly_the_registry_s_extractors_with_its_defaults() -> None:
    from fa_cli.nets import registry

    assert set(registry.EXTRACTORS) == {a.name for a in ATTENTION}
    assert registry.ARCH_DEFAULTS == {name: dict(a.defaults) for name, a in architectures.ARCHITECTURES.items()}
    for arch in ATTENTION:
        cls = architectures.import_path(arch.extractor)
        assert registry.EXTRACTORS[arch.name] is cls
        params = list(inspect.signature(cls.__init__).parameters.values())[3:]  # self, observation_space, frame_stack
        assert {p.name: p.default for p in params} == dict(arch.defaults), arch.name
        assert set(arch.defaults) <= set(architectures.ARCH_PARAMETERS)
    assert {name: cls.__name__ for name, cls in registry.ACTIVATIONS.items()} == {
        name: path.partition(":")[2] for name, path in architectures.ACTIVATIONS.items()
    }


@pytest.mark.parametrize("arch", ATTENTION, ids=[a.name for a in ATTENTION])
@pytest.mark.parametrize(("d", "frames", "overrides"), [(8, 4, {}), (5, 3, {"d_model": 8, "heads": 2, "out_dim": 6}),
                                                        (28, 1, {"features_dim": 16, "bottleneck": 3})])
def test_the_registry_counts_each_extractor_s_weights_exactly(arch, d: int, frames: int, overrides: dict) -> None:
    from fa_cli.nets import registry

    kwargs = architectures.check_arch_kwargs(arch.name, {k: v for k, v in overrides.items() if k in arch.defaults})
    space = gym.spaces.Box(-np.inf, np.inf, (d * frames,), np.float32)
    module = registry.EXTRACTORS[arch.name](space, frame_stack=frames, **kwargs)
    assert arch.extractor_weights(d, frames, kwargs) == sum(p.numel() for p in module.parameters())


def test_the_registry_holds_the_labels_colours_order_and_costs_the_other_tables_still_hold() -> None:
    # fa_cli.plots and the report read their tables from the registry: the same objects.
    from fa_cli import plots, presets
    from fa_cli.report import data as report_data

    assert architectures.ARCHS == ("mlp", "frame_attention", "feature_attention", "selective_attention",
                                   "hard_gated_attention")
    assert plots.ARCH_LABELS is architectures.ARCH_LABELS and plots.ARCH_COLOURS is architectures.ARCH_COLOURS
    assert report_data.ARCH_ORDER is architectures.ARCH_ORDER
    assert presets.ARCH_COST is architectures.ARCH_COST and architectures.ARCH_COST["mlp"] == 1.0


def test_an_attention_archs_cost_grows_with_the_tokens_of_a_frame() -> None:
    from fa_cli.presets import LUNAR, TRAIN_STEPS_PER_SECOND, frame_tokens
    from fa_cli.planning.estimate import planned_steps_per_second

    ref = architectures.REFERENCE_TOKENS
    mlp = architectures.ARCHITECTURES["mlp"]
    assert mlp.relative_cost(None) == mlp.relative_cost(8) == mlp.relative_cost(108) == 1.0
    for name in architectures.ARCHS[1:]:
        arch = architectures.ARCHITECTURES[name]
        assert sum(arch.scaling) == pytest.approx(1.0) and min(arch.scaling) >= 0.0
        # As measured at the reference; cheaper below it, more than linearly dearer above it.
        assert arch.relative_cost(None) == pytest.approx(arch.relative_cost(ref)) == pytest.approx(arch.cost)
        assert 1.0 < arch.relative_cost(8) < arch.cost < arch.relative_cost(48) < arch.relative_cost(108)
        assert arch.relative_cost(108) - 1.0 > (arch.cost - 1.0) * 108 / ref  # the d x d weights grow with d^2
        c, l, q = arch.scaling
        r = 108 / ref
        assert arch.relative_cost(108) == pytest.approx(1.0 + (arch.cost - 1.0) * (c + l * r + q * r * r))
    fa = architectures.ARCHITECTURES["frame_attention"]
    assert frame_tokens(LUNAR, 100) == 108 and frame_tokens("Pendulum-v1", 10) is None
    assert planned_steps_per_second(LUNAR, "frame_attention", 108) == pytest.approx(
        TRAIN_STEPS_PER_SECOND[LUNAR] / fa.relative_cost(108))
    assert planned_steps_per_second(LUNAR, "frame_attention") == pytest.approx(TRAIN_STEPS_PER_SECOND[LUNAR] / fa.cost)


def test_an_architecture_is_frozen_defaults_included() -> None:
    arch = architectures.ARCHITECTURES["selective_attention"]
    with pytest.raises(AttributeError):
        arch.cost = 1.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        arch.defaults["bottleneck"] = 1  # type: ignore[index]


PROBES = [True, 0, 3, -1, 1.5, "x", {}, {"a": 1}, [], [1], [1.0, 2.0], [[1]], None]


@pytest.mark.parametrize("name", list(preflight._SIGNATURE_SOURCES))
def test_signatures_read_from_source_equal_the_imported_ones(name: str) -> None:
    """What check_ppo sees without importing SB3 and torch is what inspect sees after importing them."""
    read, imported = preflight._read_signature(preflight._SIGNATURE_SOURCES[name][1], name), preflight.signature(
        name, imported=True)
    kinds = [(p.name, p.kind) for p in imported.parameters.values()]
    assert [(p.name, p.kind) for p in read.parameters.values()] == kinds
    for param in imported.parameters.values():
        mine = read.parameters[param.name].annotation
        assert preflight._describe(mine) == preflight._describe(param.annotation), param.name
        for value in PROBES:
            assert preflight._matches(mine, value) == preflight._matches(param.annotation, value), (param.name, value)


HEAVY = ("torch", "stable_baselines3")


def _imports_after(*args: str, heavy: tuple[str, ...] = HEAVY, cwd: Path = REPO) -> dict:
    """Run ``fa ARGS`` in a fresh interpreter; which heavy modules it imported, and its exit status."""
    code = (
        "import sys\nfrom fa_cli.cli import main\nsys.argv = ['fa', *sys.argv[1:]]\n"
        "try:\n    main()\nexcept SystemExit as exc:\n    code = exc.code\nelse:\n    code = 0\n"
        f"import json\nprint(json.dumps({{'code': code, 'heavy': [m for m in {heavy!r} if m in sys.modules]}}))\n"
    )
    done = subprocess.run([sys.executable, "-c", code, *args], cwd=cwd, capture_output=True, text=True, timeout=300)
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_plan_dry_run_and_status_do_not_import_torch(tmp_path: Path) -> None:
    db = str(tmp_path / "runs.sqlite")
    assert _imports_after("plan", "jobs/paper.toml", "--dry-run", "--db", db) == {"code": 0, "heavy": []}
    assert runner.invoke(app, ["plan", str(REPO / "jobs/smoke.toml"), "--db", db]).exit_code == 0
    assert _imports_after("status", "--db", db) == {"code": 0, "heavy": []}
    assert _imports_after("plan", "jobs/paper.toml", "--dry-run", "--db", db) == {"code": 0, "heavy": []}


def test_bad_input_to_the_heavy_commands_fails_before_their_imports(tmp_path: Path) -> None:
    # report needs matplotlib and scipy, render-policy torch and SB3, tensorboard torch's writer:
    # none of it is imported before their input is checked.
    heavy = (*HEAVY, "matplotlib", "scipy", "gymnasium")
    db = tmp_path / "runs.sqlite"
    shutil.copy(REPO / "runs.sqlite.example", db)
    missing = str(tmp_path / "missing.sqlite")
    (tmp_path / "afile").write_text("")
    for args in (
        ("report", "--db", missing),
        ("report", "--db", str(db), "--claims", str(tmp_path / "missing.toml")),
        ("report", "--db", str(db), "--out", str(tmp_path / "afile")),
        ("render-policy", "1", "--db", missing),
        ("render-policy", "999", "--db", str(db)),
        ("render-policy", "1", "--db", str(db), "--out", str(tmp_path / "video.avi")),
        ("render-policy", "1", "--db", str(db), "--checkpoint", "7"),
        ("tensorboard", "--db", missing),
        ("tensorboard", "--db", str(db), "--only", "nonsense"),
    ):
        assert _imports_after(*args, heavy=heavy, cwd=tmp_path) == {"code": 2, "heavy": []}, args


def test_what_only_sb3_asserts_is_refused_when_plan_writes(tmp_path: Path) -> None:
    # SB3's own assertion (batch_size > 1 with normalize_advantage) runs in the trial build only.
    spec = tmp_path / "spec.toml"
    spec.write_text('[[phase]]\nname = "p"\nenv = "LunarLanderContinuous-v3"\narch = "mlp"\nppo = { batch_size = 1 }\n')
    db = str(tmp_path / "runs.sqlite")
    assert runner.invoke(app, ["plan", str(spec), "--dry-run", "--db", db]).exit_code == 0
    result = runner.invoke(app, ["plan", str(spec), "--db", db])
    assert result.exit_code == 2 and result.output.startswith("error: ") and "batch_size" in result.output
    assert len(result.output.strip().splitlines()) == 1, result.output
    assert not Path(db).exists() or queue_counts(open_store(db, create=False)) == {}


def test_plan_dry_run_against_a_newer_database_is_one_line(tmp_path: Path) -> None:
    db = str(tmp_path / "runs.sqlite")
    store = open_store(db)
    with store.write() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '9999'"))
    store.dispose()
    result = runner.invoke(app, ["plan", str(REPO / "jobs/smoke.toml"), "--dry-run", "--db", db])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "newer than this fa" in lines[0], result.output
