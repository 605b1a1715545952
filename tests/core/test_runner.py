"""Manifests, staleness and the runner on a pipeline of test stages."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest

from merg3r_flow.errors import ConfigError, StageError
from merg3r_flow.runner import run_stage, write_stamp
from merg3r_flow.schemas.manifest import Manifest
from merg3r_flow.staleness import pipeline_status
from merg3r_flow.store import read_json
from merg3r_flow.workspace import Workspace
from tests.core import toy


@pytest.fixture()
def ws(tmp_path: Path) -> Workspace:
    toy.CALLS.clear()
    return Workspace(tmp_path / "w")


def run_all(ws: Workspace, **overrides: dict) -> list[str]:
    pipe = toy.toy_pipeline()
    ran = []
    for name in pipe.names:
        if run_stage(ws, pipe, name, overrides.get(name)).ran:
            ran.append(name)
    return ran


def states(ws: Workspace) -> dict[str, tuple[str, str]]:
    return {s.stage: (s.state, s.reason) for s in pipeline_status(ws, toy.toy_pipeline())}


def test_fresh_after_run_and_noop_second_time(ws: Workspace) -> None:
    assert {k: v[0] for k, v in states(ws).items()} == dict.fromkeys("abc", "missing")
    assert run_all(ws) == ["a", "b", "c"]
    assert {k: v[0] for k, v in states(ws).items()} == dict.fromkeys("abc", "fresh")
    assert run_all(ws) == []
    assert toy.CALLS == ["a", "b", "c"]


def test_manifest_records_everything(ws: Workspace) -> None:
    run_all(ws)
    m = read_json(ws.manifest_path("b"), Manifest)
    a = read_json(ws.manifest_path("a"), Manifest)
    assert m.stage == "b" and m.params == {"offset": 0.0, "label": "x"}
    assert m.inputs == {"a": a.output_hash}
    assert set(m.outputs) == {"sums.parquet"} and m.outputs["sums.parquet"].bytes > 0
    assert m.peak_rss_bytes > 10 * 2**20 and m.wall_time_s >= 0 and m.device == "cpu"
    assert m.summary == {"rows": 4}
    assert m.finished_at >= m.started_at


def test_parameter_change_reruns_stage_and_dependents(ws: Workspace) -> None:
    run_all(ws)
    (ws.root / "merg3r.yaml").write_text("b:\n  offset: 2.0\n")
    st = states(ws)
    assert st["a"][0] == "fresh"
    assert st["b"] == ("stale", "parameters changed: offset: 0.0 -> 2.0")
    assert st["c"] == ("stale", "upstream 'b' is stale")
    toy.CALLS.clear()
    assert run_all(ws) == ["b", "c"]
    assert toy.CALLS == ["b", "c"]


def test_upstream_change_and_same_output(ws: Workspace) -> None:
    run_all(ws)
    pipe = toy.toy_pipeline()
    # rerunning 'a' with identical output keeps 'b' fresh (hashes are of content)
    assert run_stage(ws, pipe, "a", force=True).ran
    assert states(ws)["b"][0] == "fresh"
    run_stage(ws, pipe, "a", {"n": 6})
    assert states(ws)["b"] == ("stale", "upstream 'a' changed since this ran")


def test_deleted_and_modified_outputs_are_stale(ws: Workspace) -> None:
    run_all(ws)
    (ws.stage_dir("c") / "kept.txt").write_text("tampered, longer than before......")
    assert states(ws)["c"] == ("stale", "output kept.txt was modified")
    import shutil

    shutil.rmtree(ws.stage_dir("a") / "values.zarr")
    st = states(ws)
    assert st["a"] == ("stale", "output values.zarr is missing")
    assert st["b"] == ("stale", "upstream 'a' is stale")


def test_force_reruns(ws: Workspace) -> None:
    run_all(ws)
    out = run_stage(ws, toy.toy_pipeline(), "c", force=True)
    assert out.ran and out.reason == "forced"


def test_cli_overrides_beat_file_values(ws: Workspace) -> None:
    ws.root.mkdir(parents=True)
    (ws.root / "merg3r.yaml").write_text("a:\n  n: 3\n  scale: 2.0\n")
    out = run_stage(ws, toy.toy_pipeline(), "a", {"n": 7})
    assert out.manifest.params == {"n": 7, "scale": 2.0, "fail": False}


def test_missing_upstream_is_a_clear_error(ws: Workspace) -> None:
    with pytest.raises(StageError, match=r"needs the output of 'a': run `merg3r a"):
        run_stage(ws, toy.toy_pipeline(), "b")


def test_failed_run_leaves_no_manifest_and_rerun_resumes(ws: Workspace) -> None:
    pipe = toy.toy_pipeline()
    run_stage(ws, pipe, "a")
    with pytest.raises(RuntimeError, match="injected"):
        run_stage(ws, pipe, "a", {"fail": True})
    assert not ws.manifest_path("a").exists()  # old manifest removed before the run began
    assert states(ws)["a"][0] == "missing"
    assert run_stage(ws, pipe, "a").ran


def test_lock_blocks_a_second_run_and_killed_owner_releases_it(ws: Workspace) -> None:
    import fcntl
    import subprocess
    import sys
    import time

    pipe = toy.toy_pipeline()
    lock = ws.stage_dir("a") / ".lock"
    lock.parent.mkdir(parents=True)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\n"
            "from pathlib import Path\n"
            "from merg3r_flow.lock import stage_lock\n"
            "with stage_lock(Path(sys.argv[1]), 'x'):\n"
            "    print('held', flush=True); time.sleep(60)\n",
            str(lock),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(
            StageError,
            match=rf"already running on this workspace \(host "
            rf"{socket.gethostname()}, pid {holder.pid}",
        ):
            run_stage(ws, pipe, "a")
    finally:
        holder.kill()  # SIGKILL: no cleanup code runs in the holder
        holder.wait()
    time.sleep(0.05)
    assert lock.exists()  # the file stays, the kernel released the lock with its owner
    assert run_stage(ws, pipe, "a").ran
    fd = os.open(lock, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # released after the run
    finally:
        os.close(fd)


def test_config_errors_list_valid_keys(ws: Workspace) -> None:
    ws.root.mkdir(parents=True)
    cfg = ws.root / "merg3r.yaml"
    cfg.write_text("b:\n  ofset: 1\n")
    with pytest.raises(ConfigError) as err:
        run_stage(ws, toy.toy_pipeline(), "b")
    assert str(err.value) == (
        f"{cfg}: unknown key 'b.ofset' (did you mean 'offset'?); valid keys for b: offset, label"
    )
    cfg.write_text("bb:\n  offset: 1\n")
    with pytest.raises(ConfigError, match=r"unknown section 'bb' \(did you mean 'b'\?\); valid"):
        run_stage(ws, toy.toy_pipeline(), "a")
    cfg.write_text("a:\n  n: zero\n")
    with pytest.raises(ConfigError, match=r"'a.n': Input should be a valid integer"):
        run_stage(ws, toy.toy_pipeline(), "a")
    cfg.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        run_stage(ws, toy.toy_pipeline(), "a")
    cfg.unlink()
    with pytest.raises(ConfigError, match=r"option --n: 'a.n': Input should be greater"):
        run_stage(ws, toy.toy_pipeline(), "a", {"n": 0})


def test_toml_configuration(ws: Workspace) -> None:
    ws.root.mkdir(parents=True)
    (ws.root / "merg3r.toml").write_text("[a]\nn = 2\n")
    assert run_stage(ws, toy.toy_pipeline(), "a").manifest.params["n"] == 2
    (ws.root / "merg3r.yaml").write_text("a: {}\n")
    with pytest.raises(ConfigError, match="several configuration files"):
        run_stage(ws, toy.toy_pipeline(), "a")


def test_stamp_rewritten_only_on_change(ws: Workspace, tmp_path: Path) -> None:
    pipe = toy.toy_pipeline()
    stamp = tmp_path / "a.stamp"
    assert write_stamp(ws, pipe, "a", {}, stamp)
    mtime = stamp.stat().st_mtime_ns
    assert not write_stamp(ws, pipe, "a", {}, stamp)
    assert stamp.stat().st_mtime_ns == mtime
    assert write_stamp(ws, pipe, "a", {"n": 9}, stamp)
    assert json.loads(stamp.read_text())["params"]["n"] == 9


def test_file_and_cli_values_are_validated_together(tmp_path: Path) -> None:
    from pydantic import BaseModel, ConfigDict, model_validator

    from merg3r_flow.config import resolve_params

    class Window(BaseModel):
        model_config = ConfigDict(extra="forbid")
        size: int = 100
        overlap: int = 5

        @model_validator(mode="after")
        def _check(self) -> Window:
            if self.overlap >= self.size:
                raise ConfigError(f"overlap ({self.overlap}) must be < size ({self.size})")
            return self

    # the file alone would be invalid with the default overlap; with the CLI values it is fine
    p = resolve_params(Window, "w", {"size": 4}, {"size": 10, "overlap": 3}, file_name="f.yaml")
    assert (p.size, p.overlap) == (10, 3)
    with pytest.raises(ConfigError, match=r"^f.yaml and command-line options: w: overlap \(9\)"):
        resolve_params(Window, "w", {"size": 4}, {"overlap": 9}, file_name="f.yaml")


def test_nested_unknown_key_lists_the_nested_keys() -> None:
    from pydantic import BaseModel, ConfigDict

    from merg3r_flow.config import resolve_params

    class Inner(BaseModel):
        model_config = ConfigDict(extra="forbid")
        alpha: float = 0.5

    class Outer(BaseModel):
        model_config = ConfigDict(extra="forbid")
        inner: Inner = Inner()
        k: int = 3

    with pytest.raises(ConfigError) as err:
        resolve_params(Outer, "o", {"inner": {"alpah": 1}}, None, file_name="f.yaml")
    assert str(err.value) == (
        "f.yaml: unknown key 'o.inner.alpah' (did you mean 'alpha'?); valid keys for o.inner: alpha"
    )


def test_relative_paths_in_the_file_are_relative_to_it(tmp_path: Path) -> None:
    from pydantic import BaseModel, ConfigDict

    from merg3r_flow.config import resolve_params

    class WithPath(BaseModel):
        model_config = ConfigDict(extra="forbid")
        images: Path | None = None

    got = resolve_params(WithPath, "e", {"images": "../data"}, None, base_dir=tmp_path / "w")
    assert got.images == tmp_path / "w" / ".." / "data"
    given = resolve_params(WithPath, "e", {}, {"images": Path("rel")}, base_dir=tmp_path)
    assert given.images == Path("rel")  # command-line paths stay relative to the cwd


def test_broken_upstream_is_an_error_not_a_warning(ws: Workspace) -> None:
    import shutil

    run_all(ws)
    shutil.rmtree(ws.stage_dir("a") / "values.zarr")
    with pytest.raises(
        StageError,
        match=r"cannot use the output of 'a': output values.zarr is "
        r"missing; rerun `merg3r a",
    ):
        run_stage(ws, toy.toy_pipeline(), "b", force=True)


def test_stamp_follows_a_manual_run_with_other_parameters(ws: Workspace, tmp_path: Path) -> None:
    pipe = toy.toy_pipeline()
    stamp = tmp_path / "a.stamp"
    run_stage(ws, pipe, "a")
    assert write_stamp(ws, pipe, "a", {}, stamp)
    assert not write_stamp(ws, pipe, "a", {}, stamp)
    run_stage(ws, pipe, "a", {"n": 9})  # by hand, outside make
    assert write_stamp(ws, pipe, "a", {}, stamp)  # make must rerun it with its own parameters


def test_tampered_schema_version_is_one_clear_error(ws: Workspace) -> None:
    from merg3r_flow.errors import ArtifactError

    run_all(ws)
    path = ws.manifest_path("a")
    path.write_text(path.read_text().replace('"_schema_version": 1', '"_schema_version": "1a"'))
    with pytest.raises(ArtifactError, match="invalid schema version '1a'"):
        read_json(path, Manifest)
    assert states(ws)["a"][0] == "stale"


def test_stage_lock_wait_takes_over_when_the_holder_lets_go(tmp_path: Path) -> None:
    import threading

    from merg3r_flow.lock import stage_lock

    lock = tmp_path / "s" / ".lock"
    held, release = threading.Event(), threading.Event()

    def hold() -> None:
        with stage_lock(lock, "x"):
            held.set()
            release.wait(5)

    thread = threading.Thread(target=hold)
    thread.start()
    try:
        assert held.wait(5)
        # no wait: fails at once
        with pytest.raises(StageError, match="already running"), stage_lock(lock, "x"):
            pass
        threading.Timer(0.2, release.set).start()
        with stage_lock(lock, "x", wait_s=10):  # waits until the holder lets go
            assert release.is_set()
    finally:
        release.set()
        thread.join()


def test_path_or_keyword_fields_resolve_from_the_config_folder(tmp_path: Path) -> None:
    """A ``str`` field marked PATH_OR_KEYWORDS: a relative path in the configuration file is
    taken from the file's folder, a keyword stays a keyword, a command-line value is left alone."""
    from pydantic import BaseModel, ConfigDict, Field

    from merg3r_flow.config import PATH_OR_KEYWORDS, resolve_params

    class P(BaseModel):
        model_config = ConfigDict(extra="forbid")
        source: str | None = Field(None, json_schema_extra={PATH_OR_KEYWORDS: ["exif"]})
        label: str = "x"

    base = tmp_path / "cfg"
    got = resolve_params(P, "s", {"source": "models/cams", "label": "a/b"}, None, base_dir=base)
    assert got.source == str(base / "models" / "cams") and got.label == "a/b"
    got = resolve_params(P, "s", {"source": "EXIF"}, None, base_dir=base)
    assert got.source == "EXIF"
    got = resolve_params(P, "s", {}, {"source": "rel/cams"}, base_dir=base)
    assert got.source == "rel/cams"


def test_outputs_must_be_the_declared_ones(ws: Workspace) -> None:
    """A stage that records an output its StageSpec does not declare (or misses a declared
    one) fails and writes no manifest; declaring it makes the same run pass."""
    import dataclasses

    from merg3r_flow.artifacts import ArtifactSpec
    from merg3r_flow.pipeline import Pipeline

    pipe = toy.toy_pipeline()
    a = pipe.get("a")
    wrong = dataclasses.replace(a, outputs=(ArtifactSpec("other", "other.zarr", "file"),))
    with pytest.raises(RuntimeError, match=r"values\.zarr matches 0 declared") as info:
        run_stage(ws, Pipeline((wrong, *pipe.stages[1:])), "a")
    assert "declared other.zarr was not written" in str(info.value)
    assert not ws.manifest_path("a").exists()
    right = dataclasses.replace(a, outputs=(ArtifactSpec("values", "values.zarr", "file"),))
    assert run_stage(ws, Pipeline((right, *pipe.stages[1:])), "a").ran
