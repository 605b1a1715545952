"""``merg3r run`` and ``merg3r demo``: every stage in one process, resumable, with a summary."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.errors import ConfigError
from merg3r_flow.pipeline import default_pipeline
from merg3r_flow.run_pipeline import merge_overrides, parse_settings

FAST = [
    "--set", "embed.descriptor=histogram",
    "--set", "partition.subset_size=6",
    "--set", "partition.overlap=2",
    "--set", "embed.features=sift",
]  # fmt: skip


def cli(*argv: object) -> int:
    return run_cli(build_app(), [str(a) for a in argv])


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from merg3r_flow.synth import SynthOptions, generate

    out = tmp_path_factory.mktemp("run") / "data"
    generate(
        SynthOptions(
            scene="turntable", num_frames=12, width=96, height=72, texture_size=64, seed=1
        ),
        out,
    )
    return out


def test_parse_settings_types_and_errors() -> None:
    pipe = default_pipeline()
    got = parse_settings(
        ["partition.subset_size=60", "embed.features=sift", "embed.skip-bad=true"], pipe
    )
    assert got == {
        "partition": {"subset_size": 60},
        "embed": {"features": "sift", "skip_bad": True},
    }
    assert parse_settings(["infer-subset.backend_options={noise: 1.5}"], pipe) == {
        "infer-subset": {"backend_options": {"noise": 1.5}}
    }
    with pytest.raises(ConfigError, match="did you mean 'partition'"):
        parse_settings(["partiton.subset_size=3"], pipe)
    with pytest.raises(ConfigError, match=r"STAGE\.KEY=VALUE"):
        parse_settings(["subset_size=3"], pipe)
    assert merge_overrides({"a": {"x": 1, "y": 2}}, {"a": {"y": 3}, "b": {}}) == {
        "a": {"x": 1, "y": 3},
        "b": {},
    }


def test_nested_settings_set_one_key_and_keep_the_others(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--set STAGE.MAPPING.KEY=V sets one key of a mapping parameter, keeping the other keys
    of merg3r.yaml; an unknown key is named as it was typed (--set STAGE.KEY)."""
    from merg3r_flow.params import resolve_stage_params
    from merg3r_flow.workspace import Workspace

    pipe = default_pipeline()
    got = parse_settings(["infer-subset.backend_options.mapper=incremental"], pipe)
    assert got == {"infer-subset": {"backend_options": {"mapper": "incremental"}}}
    with pytest.raises(ConfigError, match="set to a value and to keys"):
        parse_settings(["infer-subset.backend=colmap", "infer-subset.backend.x=1"], pipe)
    w = tmp_path / "w"
    w.mkdir()
    (w / "merg3r.yaml").write_text("infer-subset:\n  backend_options:\n    window: 7\n")
    spec = pipe.get("infer-subset")
    params = resolve_stage_params(Workspace(w), spec, got["infer-subset"])
    # recorded with the backend's other options at their defaults
    assert {k: params.backend_options[k] for k in ("window", "mapper")} == {
        "window": 7,
        "mapper": "incremental",
    }
    assert params.backend_options["pairing"] == "auto"
    assert cli("run", tmp_path, "-w", w, "--set", "partition.nosuch=1") == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --set partition.nosuch: unknown key 'partition.nosuch'")
    assert "option --nosuch" not in err and len(err.strip().splitlines()) == 1


def test_run_every_stage_then_noop(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    w = tmp_path / "w"
    code = cli("run", dataset / "images", "-w", w, "--backend", "simulated", *FAST)
    out = capsys.readouterr()
    assert code == 0, out.err
    names = default_pipeline().names
    for name in names:
        assert (w / name / "manifest.json").is_file(), name
        assert name in out.out  # the summary table has a row per stage
    assert f"{len(names)} of {len(names)} stages ran" in out.out
    # the options were recorded as the stages' command-line overrides
    manifest = json.loads((w / "partition" / "manifest.json").read_text())
    assert manifest["cli_overrides"] == {"subset_size": 6, "overlap": 2}
    assert (
        json.loads((w / "infer-subset" / "manifest.json").read_text())["params"]["backend"]
        == "simulated"
    )

    # status agrees: everything fresh (it re-applies the recorded overrides)
    assert cli("status", w, "--json") == 0
    states = json.loads(capsys.readouterr().out)
    assert {s["state"] for s in states} == {"fresh"}

    # a second run is a no-op
    code = cli("run", dataset / "images", "-w", w, "--backend", "simulated", *FAST)
    out = capsys.readouterr()
    assert code == 0, out.err
    assert f"0 of {len(names)} stages ran" in out.out

    # one changed option reruns that stage and what follows, nothing before it
    code = cli(
        "run", dataset / "images", "-w", w, "--backend", "simulated", *FAST,
        "--set", "track.min_length=3", "--upto", "track",
    )  # fmt: skip
    out = capsys.readouterr()
    assert code == 0, out.err
    assert f"1 of {names.index('track') + 1} stages ran" in out.out


def test_run_shows_its_plan_first_and_dry_run_runs_nothing(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A later run without an earlier --set says, before anything runs, which finished stage
    it would redo with which reverted parameter; --dry-run stops there."""
    w = tmp_path / "w"
    argv = ["run", dataset / "images", "-w", w, "--backend", "simulated"]
    assert cli(*argv, *FAST, "--upto", "partition") == 0
    before = (w / "partition" / "manifest.json").stat().st_mtime_ns
    capsys.readouterr()
    assert cli(*argv, *FAST, "--upto", "partition", "--dry-run") == 0
    err = capsys.readouterr().err
    assert "plan: embed, order, partition fresh" in err and "plan: nothing to run" in err
    reverted = [
        "--set",
        "embed.descriptor=histogram",
        "--set",
        "embed.features=sift",
    ]  # no partition
    assert cli(*argv, *reverted, "--upto", "partition", "--dry-run") == 0
    err = " ".join(capsys.readouterr().err.split())
    assert (
        "plan: partition will run: parameters changed: overlap: 2 -> 5, subset_size: 6 -> 100"
        in err
    )
    assert "(replaces its finished output)" in err
    assert (w / "partition" / "manifest.json").stat().st_mtime_ns == before  # nothing ran
    # without --dry-run the plan comes first, then the stages
    assert cli(*argv, *reverted, "--upto", "partition") == 0
    err = capsys.readouterr().err
    assert err.index("plan: partition will run") < err.index("partition: done")


def test_run_errors_are_one_line(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli("run", tmp_path / "nope", "-w", tmp_path / "w") == 2
    assert "no such image folder" in capsys.readouterr().err
    assert cli("run", dataset / "images", "-w", tmp_path / "w", "--upto", "alignn") == 2
    assert "did you mean 'align'" in capsys.readouterr().err
    assert cli("run", dataset / "images", "-w", tmp_path / "w", "--set", "order.kk=3") == 2
    err = capsys.readouterr().err
    assert "kk" in err and len(err.strip().splitlines()) == 1


def test_demo_small(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The demo path on a small scene with fast backends (the README's default demo is run by
    .ci/run)."""
    folder = tmp_path / "demo"
    code = cli(
        "demo", folder, "--frames", "12", "--scene", "turntable",
        "--set", "infer-subset.backend=simulated", *FAST,
    )  # fmt: skip
    out = capsys.readouterr()
    assert code == 0, out.err
    metrics = json.loads((folder / "work" / "eval" / "metrics.json").read_text())
    assert metrics["num_registered"] >= 8
    assert str(folder / "work" / "eval" / "metrics.json") in out.out
    assert "ATE" in out.out
    # rerun: the scene is reused and every stage is fresh
    code = cli(
        "demo", folder, "--frames", "12", "--scene", "turntable",
        "--set", "infer-subset.backend=simulated", *FAST,
    )  # fmt: skip
    out = capsys.readouterr()
    assert code == 0, out.err
    assert "reusing the synthetic scene" in out.err
    assert "stages ran" in out.out and " 0 of " in out.out


def test_demo_refuses_a_foreign_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "demo" / "data").mkdir(parents=True)
    (tmp_path / "demo" / "data" / "mine.txt").write_text("user data")
    assert cli("demo", tmp_path / "demo", "--frames", "12") == 2
    assert "not a synthetic dataset" in capsys.readouterr().err
    assert (tmp_path / "demo" / "data" / "mine.txt").is_file()


def test_make_stamps_writes_what_each_stage_command_writes(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """One ``make-stamps`` process writes the stamps that ``STAGE W ARGS --write-stamp F``
    writes one stage (or unit) at a time, byte for byte; it rewrites none of them when nothing
    changed, and only the changed stage's when one option changes."""
    from merg3r_flow.workspace import Workspace

    w, alone = tmp_path / "w", tmp_path / "alone"
    ws = Workspace(w)
    embed = ["--images", dataset / "images", "--descriptor", "histogram", "--features", "sift"]
    assert cli("embed", w, *embed) == 0
    assert cli("order", w, "--k", "4") == 0
    assert cli("partition", w, "--subset-size", "6", "--overlap", "2") == 0
    groups = [
        "::embed", *embed, "::order", "--k", "4", "::partition", "--subset-size", "6",
        "--overlap", "2", "::infer-subset", "--backend", "simulated", "::align",
    ]  # fmt: skip
    assert cli("make-stamps", w, "--", *groups) == 0
    assert cli("make-stamps", w, "--units", "--", "::infer-subset", "--backend", "simulated") == 0
    alone.mkdir()
    expected = {
        "embed": ["embed", w, *embed],
        "order": ["order", w, "--k", "4"],
        "partition": ["partition", w, "--subset-size", "6", "--overlap", "2"],
        "infer-subset": ["infer-subset", w, "--backend", "simulated"],
        "align": ["align", w],
    }
    for stage, argv in expected.items():
        assert cli(*argv, "--write-stamp", alone / f"{stage}.stamp") == 0
        assert ws.stamp_path(stage).read_text() == (alone / f"{stage}.stamp").read_text(), stage
    unit_stamps = sorted((ws.stamps_dir / "infer-subset").glob("*.stamp"))
    assert len(unit_stamps) >= 2
    for k, stamp in enumerate(unit_stamps):
        one = alone / f"unit{k}.stamp"
        assert (
            cli("infer-subset", w, "--subset", k, "--backend", "simulated", "--write-stamp", one)
            == 0
        )
        assert stamp.read_text() == one.read_text()

    # the stages that ran with these options keep their stamps (a unit that has not run is
    # rewritten each time, by design: see write_unit_stamp)
    stamps = [ws.stamp_path(s) for s in ("embed", "order", "partition")]
    before = {p: p.stat().st_mtime_ns for p in stamps}
    assert cli("make-stamps", w, "--", *groups) == 0
    assert {p: p.stat().st_mtime_ns for p in stamps} == before
    changed = [g if g != "4" else "5" for g in groups]
    assert cli("make-stamps", w, "--", *changed) == 0
    after = {p for p in stamps if p.stat().st_mtime_ns != before[p]}
    assert after == {ws.stamp_path("order")}
    assert '"k":5' in ws.stamp_path("order").read_text().replace(" ", "")

    capsys.readouterr()
    assert cli("make-stamps", w, "--", "::ordr") == 2
    assert "unknown stage 'ordr'" in capsys.readouterr().err
    assert cli("make-stamps", w, "--", "--k", "4", "::order") == 2
    assert "before the first '::STAGE'" in capsys.readouterr().err
    assert cli("make-stamps", w, "--", "::order", "::order") == 2
    assert "named twice" in capsys.readouterr().err
    assert cli("make-stamps", w, "--", "::order", "--kk", "4") == 2  # the stage's own parser
    assert "--kk" in capsys.readouterr().err
    assert cli("make-stamps", w, "--units", "--", "::order") == 2
    assert "has no units" in capsys.readouterr().err


def test_make_units_and_unit_stamps_refuse_bad_requests(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    w = tmp_path / "w"
    out = tmp_path / "units.mk"
    # the units of infer-subset need partition: a one-line error naming what to run
    assert cli("make-units", w, "infer-subset", "--out", out) == 2
    assert "run `merg3r embed" in capsys.readouterr().err and not out.exists()
    assert cli("make-units", w, "infer-subsett", "--out", out) == 2
    assert "unknown stage 'infer-subsett'" in capsys.readouterr().err
    assert cli("make-units", w, "order", "--out", out) == 2
    assert "has no units" in capsys.readouterr().err
    code = cli("infer-subset", w, "--subset", "0,1", "--write-stamp", tmp_path / "s.stamp")
    assert code == 2
    assert "one --subset" in capsys.readouterr().err
