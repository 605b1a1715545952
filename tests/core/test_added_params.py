"""A parameter added since a run was recorded: the run stays fresh while the new parameter is
at its default (the recorded values read through the current model), and is stale once it is
set to another value; the same for a backend option added inside ``backend_options``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.config import params_dict
from merg3r_flow.hashing import hash_json
from merg3r_flow.pipeline import Pipeline
from merg3r_flow.stages import STAGES
from merg3r_flow.staleness import same_params
from tests.conftest import tiny_turntable

PIPELINE = Pipeline(STAGES)


def cli(*argv: object) -> int:
    return run_cli(build_app(lambda: PIPELINE), [str(a) for a in argv])


@pytest.fixture(scope="module")
def images(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_turntable(tmp_path_factory.mktemp("added")) / "images"


def _drop(path: Path, key: str) -> dict:
    """Rewrite the manifest at ``path`` as an earlier version without ``key`` would have."""
    manifest = json.loads(path.read_text())
    old = {k: v for k, v in manifest["params"].items() if k != key}
    assert len(old) == len(manifest["params"]) - 1
    manifest.update(params=old, params_hash=hash_json(old))
    path.write_text(json.dumps(manifest))
    return old


def test_a_run_recorded_before_a_parameter_existed_stays_fresh_at_its_default(
    images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    w = tmp_path / "w"
    assert cli("embed", w, "--images", images, "--descriptor", "tiny", "--features", "sift") == 0
    assert cli("order", w) == 0
    assert cli("partition", w, "--subset-size", 6, "--overlap", 2) == 0
    path = w / "partition" / "manifest.json"
    old = _drop(path, "stride")  # as recorded before partition.stride was added
    stamp = tmp_path / "partition.stamp"
    capsys.readouterr()
    assert cli("partition", w, "--subset-size", 6, "--overlap", 2) == 0
    assert "fresh" in capsys.readouterr().out
    assert json.loads(path.read_text())["params"] == old  # not rerun
    assert cli("status", w) == 0
    assert "partition" in (out := capsys.readouterr().out) and "stride" not in out
    # Make's stamp agrees: nothing drifted
    assert cli("partition", w, "--subset-size", 6, "--overlap", 2, "--write-stamp", stamp) == 0
    # the added parameter set to another value than its default is a change
    assert cli("partition", w, "--subset-size", 6, "--overlap", 2, "--stride", 2) == 0
    assert "parameters changed: stride: None -> 2" in capsys.readouterr().out
    assert json.loads(path.read_text())["params"]["stride"] == 2


def test_a_backend_option_added_since_is_read_at_its_default() -> None:
    spec = PIPELINE.get("infer-subset")
    current = params_dict(spec.params(backend="colmap"))
    assert current["backend_options"]["verify_shared_focal"] is True
    old = json.loads(json.dumps(current))
    del old["backend_options"]["verify_shared_focal"]
    assert same_params(hash_json(old), old, current, spec)
    assert not same_params(hash_json(old), old, current)  # without the spec: by hash alone
    changed = json.loads(json.dumps(current))
    changed["backend_options"]["verify_shared_focal"] = False
    assert not same_params(hash_json(old), old, changed, spec)
    # values the current model refuses never match (a removed or misspelt option)
    odd = {**old, "backend_options": {**old["backend_options"], "no_such_option": 1}}
    assert not same_params(hash_json(odd), odd, current, spec)
