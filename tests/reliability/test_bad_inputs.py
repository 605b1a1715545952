"""Bad inputs through the CLI that the stage tests do not already cover: one image, a tampered
upstream artifact of unchanged size, subsets that register no frame, a disconnected scene (two
unrelated places in one folder: the largest is reconstructed, the other reported), in one subset
and split into several (each place partitioned on its own).

Covered elsewhere: empty folder, missing folder, zero-byte / truncated / non-image files and
duplicates (tests/stages/test_front_stages.py, tests/embed/test_catalog.py), tiny images, EXIF
orientation, gray / RGBA / 16-bit (tests/embed/test_imageio.py), unicode and spaces
(tests/embed/test_catalog.py), N <= subset size and two images (test_front_stages.py), NaN /
infinite model output (tests/stages/test_infer_subset.py), truncated or schema-mismatched
artifacts (tests/core/test_store.py, tests/core/test_runner.py), distractor frames
(tests/ordering/test_order_quality.py).
"""

from __future__ import annotations

import itertools
import shutil
from pathlib import Path

import numpy as np
import pytest

from benchmarks import bench_crash as bc
from merg3r_flow.backends import registry
from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.staleness import tree_size


def cli(*argv: object) -> int:
    return run_cli(build_app(), [str(a) for a in argv])


def _error(capsys: pytest.CaptureFixture[str]) -> str:
    """The one error line, last on stderr (``run`` prints its progress before it)."""
    lines = capsys.readouterr().err.strip().splitlines()
    assert [x for x in lines if x.startswith("error:")] == lines[-1:], lines
    return lines[-1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return bc.make_dataset(tmp_path_factory.mktemp("bad") / "data", frames=12).parent


@pytest.fixture(scope="module")
def front(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A workspace run through partition."""
    w = tmp_path_factory.mktemp("front") / "w"
    assert cli("run", dataset / "images", "-w", w, *bc.FAST, "--upto", "partition") == 0
    return w


def test_one_image_fails_with_a_clear_reason(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = tmp_path / "data"
    shutil.copytree(dataset / "gt", data / "gt")
    (data / "images").mkdir()
    first = sorted((dataset / "images").iterdir())[0]
    shutil.copy(first, data / "images" / first.name)
    w = tmp_path / "w"
    assert cli("run", data / "images", "-w", w, *bc.FAST) == 2
    err = _error(capsys)  # said up front, by the first stage
    assert "only 1 usable image" in err and "needs at least 2 overlapping images" in err
    assert not (w / "embed" / "manifest.json").exists()


def _tamper_keeping_size(zarr_path: Path) -> None:
    """Swap two descriptors so that the group's bytes change but neither its size nor its
    files' modification times do (bit rot: only rehashing can see it)."""
    import os

    import zarr

    before = tree_size(zarr_path)
    times = {p: p.stat() for p in zarr_path.rglob("*") if p.is_file()}
    group = zarr.open_group(str(zarr_path), mode="r+")
    original = group["descriptors"][...]
    for i, j in itertools.combinations(range(original.shape[0]), 2):
        swapped = original.copy()
        swapped[[i, j]] = swapped[[j, i]]
        group["descriptors"][...] = swapped
        if tree_size(zarr_path) == before:
            for path, st in times.items():
                os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
            return
    raise AssertionError("no swap kept the size")


def test_a_same_size_tampered_upstream_is_refused_before_use(
    dataset: Path, front: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Freshness compares sizes and times (rehashing what was written since); a stage about to
    read an upstream artifact rehashes it, which catches what kept both."""
    w = tmp_path / "w"
    shutil.copytree(front, w)
    descriptors = w / "embed" / "descriptors.zarr"
    _tamper_keeping_size(descriptors)
    order_manifest = (w / "order" / "manifest.json").read_text()
    capsys.readouterr()
    # a plain stage and the fanned-out infer-subset
    for argv in (("order", w, "--force"), ("infer-subset", w, "--backend", "simulated")):
        assert cli(*argv) == 2
        err = _error(capsys)
        assert f"cannot use {descriptors}: its content does not match the hash" in err
        assert f"rerun `merg3r embed {w} --force` with the options it was run with" in err
    # refused before anything was touched: the old order output stands, nothing was inferred
    assert (w / "order" / "manifest.json").read_text() == order_manifest
    assert not (w / "infer-subset").exists()
    argv = ("--images", dataset / "images", "--descriptor", "histogram")
    assert cli("embed", w, "--force", *argv) == 0
    capsys.readouterr()
    assert cli("order", w) == 0  # embed is deterministic: the repaired output is the old one
    assert "fresh, nothing to do" in capsys.readouterr().out


def test_subsets_that_register_no_frame(
    front: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A model that returns NaN for every frame: infer-subset degrades (nothing registered),
    align stops with one line."""
    import pyarrow.parquet as pq

    monkeypatch.setitem(
        registry.BACKENDS, "fake", registry.BackendEntry("tests.stages.fake_backend", "test")
    )
    w = tmp_path / "w"
    shutil.copytree(front, w)
    # subsets of equal size (12 frames, T = 6, O = 3: three of 6), so that NaN at every position
    # of the smallest subset is NaN for every frame (front's T = 6, O = 2 gives sizes 6, 5, 5)
    assert cli("partition", w, "--subset-size", "6", "--overlap", "3") == 0
    sizes = np.bincount(pq.read_table(w / "partition" / "subsets.parquet")["subset_id"].to_numpy())
    assert sizes.min() == sizes.max()
    positions = list(range(int(sizes.min())))
    (w / "merg3r.yaml").write_text(
        f"infer-subset:\n  backend: fake\n  backend_options:\n    nan_frames: {positions}\n"
    )
    assert cli("infer-subset", w) == 0
    out = capsys.readouterr().out
    assert "registered=0" in out
    assert cli("align", w) == 2
    err = _error(capsys)
    assert err.startswith("error: infer-subset registered no frame in its 3 subset(s)")
    assert "subset 0 (6 images)" in err and "nothing to align" in err


def _two_places(tmp_path: Path) -> Path:
    """A folder with two unrelated places: a room orbit of 24 frames and a facade walk of 20
    (160x120), named ``room ...`` and ``facade ...``. (A house orbit was the second place
    until its ALIKED-VLAD descriptors linked to the room's on another CPU: cross-place cosine
    up to 0.12, one descriptor group; the facade stays a group of its own.)"""
    from merg3r_flow.synth import SynthOptions, generate

    images = tmp_path / "two places"
    images.mkdir()
    for scene, trajectory, frames, seed in (("room", "orbit", 24, 1), ("facade", "walk", 20, 2)):
        generate(
            SynthOptions(
                scene=scene, trajectory=trajectory, num_frames=frames, width=160, height=120,
                seed=seed,
            ),
            tmp_path / scene,
        )  # fmt: skip
        for path in sorted((tmp_path / scene / "images").iterdir()):
            shutil.copy(path, images / f"{scene} {path.name}")
    return images


@pytest.mark.slow
def test_disconnected_scene_reconstructs_the_largest_group(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Two unrelated places in one folder (a room orbit of 24 frames and a facade walk of 20),
    one subset (the default for N <= 100; both descriptor groups are below min_group_images =
    50, so they stay together): the subset's SfM builds its largest model, the room; no facade
    frame is in the exported model and each one's fate says why."""
    import pyarrow.parquet as pq
    import pycolmap

    images = _two_places(tmp_path)
    w = tmp_path / "w"
    argv = ["--set", "embed.features=sift", "--set", "export.dense=false"]
    argv += ["--set", "infer-subset.backend_options={num_threads: 1}"]  # bitwise reproducible
    capsys.readouterr()
    assert cli("run", images, "-w", w, *argv) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "images are not in the model (infer-subset" in out
    assert f"`merg3r inspect {w} export`" in out

    model = pycolmap.Reconstruction(w / "export" / "sparse" / "0")
    registered = {image.name for image in model.images.values()}
    assert len(registered) >= 8 and all(n.startswith("room") for n in registered)
    # the report: every facade frame's fate names the stage and the subset that left it out
    fates = pq.read_table(w / "export" / "images.parquet").to_pylist()
    assert {f["relpath"] for f in fates if f["registered"]} == registered
    facade = [f for f in fates if f["relpath"].startswith("facade")]
    assert len(facade) == 20
    assert all(
        f["stage"] == "infer-subset"
        and f["reason"].startswith("not registered by subset 0; track could not register it: ")
        for f in facade
    ), facade


@pytest.mark.slow
def test_disconnected_scene_split_into_subsets_reconstructs_the_largest_group(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The same two places with subsets of at most 20 images and ``partition.split_groups``
    (off by default). order labels the facade frames as a detached descriptor group; both
    groups (24 and 20 >= 20 // 2) are partitioned on their own, so no subset mixes the places,
    and align keeps the component with the most registered frames: one place is in the model,
    most of its frames registered, and every frame of the other place has its fate. Without
    the split every interleaved subset mixed both places: 6 of the 44 frames registered.
    (Measured: with global mapping in the subsets the room's 24/24; with the incremental
    default the facade's single subset can register more frames than the room's two.)"""
    import pyarrow.parquet as pq
    import pycolmap

    images = _two_places(tmp_path)
    w = tmp_path / "w"
    argv = ["--set", "embed.features=sift", "--set", "export.dense=false"]
    # the split is what is tested: aliked-vlad's descriptors separate the two places here
    # (local-vlad's SIFT VLAD, the default, links them at 0.069, just over its group threshold)
    argv += ["--set", "embed.descriptor=aliked-vlad"]
    argv += ["--set", "infer-subset.backend_options={num_threads: 1}"]  # bitwise reproducible
    argv += ["--set", "partition.subset_size=20", "--set", "partition.split_groups=true"]
    argv += ["--accept-partial"]  # one of two places: possibly under half of the images
    capsys.readouterr()
    assert cli("run", images, "-w", w, *argv) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert f"`merg3r inspect {w} export`" in out

    rows = pq.read_table(w / "embed" / "catalog.parquet").to_pylist()
    catalog = {r["image_id"]: r["relpath"] for r in rows}
    order = pq.read_table(w / "order" / "order.parquet").to_pylist()
    assert not any(r["is_outlier"] for r in order)
    place_group = {(catalog[r["image_id"]].split()[0], r["group"]) for r in order}
    assert place_group == {("room", 0), ("facade", 1)}
    subsets: dict[int, set[str]] = {}
    for r in pq.read_table(w / "partition" / "subsets.parquet").to_pylist():
        subsets.setdefault(r["subset_id"], set()).add(catalog[r["image_id"]].split()[0])
        assert r["group"] == (0 if catalog[r["image_id"]].startswith("room") else 1)
    assert all(len(places) == 1 for places in subsets.values())  # no subset mixes the places
    assert len(subsets) == 3  # the room's 24 frames in two subsets, the facade's 20 in one

    model = pycolmap.Reconstruction(w / "export" / "sparse" / "0")
    registered = {image.name for image in model.images.values()}
    kept = {n.split()[0] for n in registered}
    assert len(kept) == 1 and len(registered) >= 8  # one place only (measured 11-24 frames)
    fates = pq.read_table(w / "export" / "images.parquet").to_pylist()
    assert {f["relpath"] for f in fates if f["registered"]} == registered
    place = next(iter(kept))
    other = [f for f in fates if not f["relpath"].startswith(place)]
    assert len(other) in (20, 24)
    for f in other:
        assert f["stage"] in ("align", "infer-subset") and f["reason"]
        if f["stage"] == "align":  # the facade's subset formed its own component
            assert "not in the largest aligned component" in f["reason"]


def test_a_partial_model_says_so_and_fails_unless_accepted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Subsets that lose most views (the simulated backend's ``unregistered_rate``) and no
    registration against the tracks: the model holds under half of the images, so ``run``
    prints one loud line and exits 3; ``--accept-partial`` (or a lower ``--min-registered``)
    exits 0 on the same, fresh, workspace."""
    import yaml

    images = bc.make_dataset(tmp_path / "data", frames=20)
    w = tmp_path / "w"
    w.mkdir()
    (w / "merg3r.yaml").write_text(yaml.safe_dump({
        "infer-subset": {"backend_options": {"unregistered_rate": 0.55}},
        "track": {"localise": {"enabled": False}},
    }))  # fmt: skip
    argv = ["run", images, "-w", w, *bc.FAST]
    capsys.readouterr()
    assert cli(*argv) == 3
    err = " ".join(capsys.readouterr().err.split())
    assert "PARTIAL MODEL: only " in err and "usable images are registered" in err
    assert "--accept-partial" in err
    assert cli(*argv, "--accept-partial") == 0
    assert "PARTIAL MODEL" in capsys.readouterr().err  # still said, but accepted
    assert cli(*argv, "--min-registered", "0.05") == 0
    assert "PARTIAL MODEL" not in capsys.readouterr().err
