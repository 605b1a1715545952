"""embed -> order -> partition end to end from the CLI, on synthetic and real images."""

from __future__ import annotations

import itertools
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.devices import cuda_available
from merg3r_flow.schemas.artifacts import (
    CatalogRow,
    DescriptorsGroup,
    OrderRow,
    SimilarityGroup,
    SubsetRow,
)
from merg3r_flow.store import open_zarr, read_table, write_table


def cli(*argv: str) -> int:
    return run_cli(build_app(), [str(a) for a in argv])


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from merg3r_flow.synth import SynthOptions, generate

    out = tmp_path_factory.mktemp("scene") / "room"
    generate(
        SynthOptions(
            scene="room",
            num_frames=24,
            width=96,
            height=72,
            texture_size=64,
            cloud_points=2000,
            seed=1,
            texture_tiling="mirrored",  # the renders before 5be7a13, as these tests were written
        ),
        out,
    )
    return out


def test_front_half_end_to_end(scene: Path, tmp_path: Path) -> None:
    w = tmp_path / "w"
    assert (
        cli(
            "embed",
            w,
            "--images",
            scene / "images",
            "--descriptor",
            "histogram",
            "--features",
            "sift",
        )
        == 0
    )
    assert cli("order", w) == 0
    assert cli("partition", w, "--subset-size", "10", "--overlap", "3") == 0

    catalog = read_table(w / "embed" / "catalog.parquet", CatalogRow)
    assert catalog.num_rows == 24 and all(catalog.column("usable").to_pylist())
    group, attrs = open_zarr(w / "embed" / "descriptors.zarr", DescriptorsGroup)
    desc = group["descriptors"][:]
    assert desc.shape == (24, attrs.dimension) and attrs.backend == "histogram"
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    assert attrs.image_root == str((scene / "images").resolve())

    order = read_table(w / "order" / "order.parquet", OrderRow)
    ids = order.column("image_id").to_pylist()
    assert sorted(ids) == list(range(24))
    kept = [i for i, o in zip(ids, order.column("is_outlier").to_pylist(), strict=True) if not o]
    assert order.column("group").to_pylist() == [0] * 24  # below 32 images: no detection
    sim, sattrs = open_zarr(w / "order" / "similarity.zarr", SimilarityGroup)
    assert sim["similarity"].shape == (24, 24)
    assert sattrs.path_weight <= sattrs.upper_bound + 1e-6
    assert 0.0 <= sattrs.gap < 0.2

    subsets = read_table(w / "partition" / "subsets.parquet", SubsetRow).to_pylist()
    members: dict[int, list[int]] = {}
    for row in subsets:
        members.setdefault(row["subset_id"], []).append(row["image_id"])
    assert set().union(*map(set, members.values())) == set(kept)
    assert all(len(m) <= 10 for m in members.values())
    for s in range(len(members) - 1):
        assert len(set(members[s]) & set(members[s + 1])) == 3
    assert {row["group"] for row in subsets} == {0}


def test_partition_splits_the_groups_of_order(scene: Path, tmp_path: Path) -> None:
    """order.parquet's ``group`` column drives the partition stage: with the groups rewritten
    (image ids >= 14, scattered along the path, as group 1; ids 12 and 13 as group 2), group 1
    (10 images >= T // 2 = 5) is partitioned on its own and group 2 (2 images) stays with group
    0; ``split_groups=False`` mixes them again. (The stage's ``run`` is called directly: the CLI
    refuses a modified upstream artifact.)"""
    from merg3r_flow.pipeline import StageContext
    from merg3r_flow.stages.partition import PartitionParams
    from merg3r_flow.stages.partition import run as run_partition
    from merg3r_flow.workspace import Workspace

    w = tmp_path / "w"
    assert (
        cli(
            "embed",
            w,
            "--images",
            scene / "images",
            "--descriptor",
            "histogram",
            "--features",
            "sift",
        )
        == 0
    )
    assert cli("order", w) == 0
    order_dir = tmp_path / "order"
    shutil.copytree(w / "order", order_dir)
    rows = read_table(order_dir / "order.parquet", OrderRow).to_pylist()
    for r in rows:
        r["group"] = 1 if r["image_id"] >= 14 else 2 if r["image_id"] >= 12 else 0
    write_table(
        order_dir / "order.parquet",
        OrderRow,
        {k: [r[k] for r in rows] for k in OrderRow.model_fields},
    )

    def partition(**params: object) -> tuple[dict[int, set[int]], dict[int, int], dict]:
        out = tmp_path / "partition"
        out.mkdir(exist_ok=True)
        given = {"subset_size": 10, "overlap": 3, "split_groups": True, "strategy": "interleave"}
        opts = PartitionParams(**{**given, **params})
        inputs = {"embed": w / "embed", "order": order_dir}  # the stage's upstream, order edited
        result = run_partition(StageContext(Workspace(w), opts, out, inputs))
        members: dict[int, set[int]] = {}
        group: dict[int, int] = {}
        for row in read_table(out / "subsets.parquet", SubsetRow).to_pylist():
            members.setdefault(row["subset_id"], set()).add(row["image_id"])
            assert group.setdefault(row["subset_id"], row["group"]) == row["group"]
        return members, group, result.summary

    members, group, summary = partition()
    ids = sorted(members)
    assert [group[s] for s in ids] == sorted(group[s] for s in ids)  # group 0's subsets first
    assert set().union(*(members[s] for s in ids if group[s] == 1)) == set(range(14, 24))
    assert set().union(*(members[s] for s in ids if group[s] == 0)) == set(range(14))
    assert set(group.values()) == {0, 1} and all(len(m) <= 10 for m in members.values())
    assert summary["partitioned_groups"] == 2 and summary["subsets"] == len(ids)
    members, group, summary = partition(split_groups=False)
    assert set(group.values()) == {0} and summary["partitioned_groups"] == 1
    assert any(min(m) < 14 <= max(m) for m in members.values())


def test_one_subset_when_n_is_at_most_t(scene: Path, tmp_path: Path) -> None:
    w = tmp_path / "w"
    assert cli("embed", w, "--images", scene / "images", "--descriptor", "tiny") == 0
    assert cli("order", w) == 0
    assert cli("partition", w) == 0  # T = 100 > 24 images
    subsets = read_table(w / "partition" / "subsets.parquet", SubsetRow)
    assert set(subsets.column("subset_id").to_pylist()) == {0}


def test_two_images(scene: Path, tmp_path: Path) -> None:
    images = tmp_path / "two"
    images.mkdir()
    for p in sorted((scene / "images").iterdir())[:2]:
        shutil.copy(p, images / p.name)
    w = tmp_path / "w"
    for argv in (
        ("embed", w, "--images", images, "--descriptor", "tiny"),
        ("order", w),
        ("partition", w, "--subset-size", "2", "--overlap", "1"),
    ):
        assert cli(*argv) == 0
    order = read_table(w / "order" / "order.parquet", OrderRow)
    assert order.num_rows == 2


def test_bad_inputs_are_one_line_errors(
    scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    w = tmp_path / "w"
    assert cli("embed", w) == 2
    assert "embed needs the input images: pass --images" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli("embed", w, "--images", empty, "--descriptor", "tiny", "--features", "sift") == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and str(empty) in err and len(err.strip().splitlines()) == 1
    assert cli("embed", w, "--images", tmp_path / "absent") == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli("embed", w, "--images", empty, "--backend", "nosuch") == 2
    assert "unknown descriptor backend 'nosuch'" in capsys.readouterr().err
    assert cli("order", w) == 2
    assert "needs the output of 'embed'" in capsys.readouterr().err
    assert not (w / "embed" / "manifest.json").exists()


def test_corrupt_files_skip_bad_and_duplicates(
    scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    images = tmp_path / "imgs"
    shutil.copytree(scene / "images", images)
    first = sorted(images.iterdir())[0]
    shutil.copy(first, images / "zz_copy.png")
    (images / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    (images / "empty.jpg").write_bytes(b"")
    w = tmp_path / "w"
    assert cli("embed", w, "--images", images, "--descriptor", "tiny") == 2
    err = capsys.readouterr().err
    assert "broken.png" in err and "empty.jpg" in err and "--skip-bad" in err
    assert not (w / "embed" / "manifest.json").exists()
    assert cli("embed", w, "--images", images, "--descriptor", "tiny", "--skip-bad") == 0
    rows = {
        r["relpath"]: r for r in read_table(w / "embed" / "catalog.parquet", CatalogRow).to_pylist()
    }
    assert rows["broken.png"]["status"] == "bad" and not rows["broken.png"]["usable"]
    assert rows["zz_copy.png"]["duplicate_of"] == rows[first.name]["image_id"]
    assert not rows["zz_copy.png"]["usable"]
    group, _ = open_zarr(w / "embed" / "descriptors.zarr", DescriptorsGroup)
    assert group["descriptors"].shape[0] == 24


def test_video_input(scene: Path, tmp_path: Path) -> None:
    video = tmp_path / "walk.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (96, 72))
    for p in sorted((scene / "images").iterdir())[:20]:
        writer.write(cv2.imread(str(p)))
    writer.release()
    w = tmp_path / "w"
    assert cli("embed", w, "--images", video, "--descriptor", "tiny", "--video-fps", "5") == 0
    catalog = read_table(w / "embed" / "catalog.parquet", CatalogRow)
    assert catalog.num_rows == 10  # 2 s of video at 5 frames/s
    assert (w / "embed" / "frames").is_dir()


@pytest.mark.slow
def test_default_backend_on_a_real_scene(shared_data: Path, tmp_path: Path) -> None:
    """temple_ring (16 views on a ring): the default offline backend orders it sensibly."""
    from merg3r_flow.io.reference import load_reference

    w = tmp_path / "w"
    assert cli("embed", w, "--images", shared_data / "temple_ring" / "images") == 0
    assert cli("order", w) == 0
    ref = load_reference(shared_data / "temple_ring")
    catalog = read_table(w / "embed" / "catalog.parquet", CatalogRow).to_pylist()
    name = {r["image_id"]: Path(r["relpath"]).name for r in catalog}
    order = read_table(w / "order" / "order.parquet", OrderRow).to_pylist()
    path = [name[r["image_id"]] for r in order if not r["is_outlier"]]
    # one descriptor group (16 images: below order's 32, no detection), so one subset as before
    assert [r["group"] for r in order] == [0] * 16
    assert cli("partition", w) == 0
    subsets = read_table(w / "partition" / "subsets.parquet", SubsetRow).to_pylist()
    assert {(r["subset_id"], r["group"]) for r in subsets} == {(0, 0)} and len(subsets) == 16
    centres = dict(zip(ref.cameras.names, ref.cameras.centers(), strict=True))
    step = np.mean([np.linalg.norm(centres[a] - centres[b]) for a, b in itertools.pairwise(path)])
    rng = np.random.default_rng(0)
    names = list(ref.cameras.names)
    random_steps = []
    for _ in range(20):
        perm = rng.permutation(names)
        random_steps.append(
            np.mean([np.linalg.norm(centres[a] - centres[b]) for a, b in itertools.pairwise(perm)])
        )
    assert step < 0.6 * float(np.mean(random_steps))


def test_device_option(scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    w = tmp_path / "w"
    images = scene / "images"
    argv = ("--descriptor", "histogram", "--features", "sift", "--device", "cuda")
    assert cli("embed", w, "--images", images, *argv) == 2
    err = capsys.readouterr().err
    if cuda_available():  # the descriptor backend cannot use it
        assert "runs on the CPU only; drop --device cuda" in err
    else:  # an explicit CUDA device that is not there: said at once, in one line
        assert "--device cuda: no CUDA device" in err and len(err.strip().splitlines()) == 1
    assert cli("embed", w, "--images", images, "--descriptor", "histogram", "--device", "cpu") == 0
    assert cli("order", w, "--help") == 0
    assert "--device" not in capsys.readouterr().out


def test_dinov2_with_mnn_rescoring(
    scene: Path, tmp_path: Path, tiny_dinov2: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The paper's DINO similarity path, with a tiny randomly-initialised DINOv2."""
    weights = tiny_dinov2
    w = tmp_path / "w"
    (tmp_path / "w").mkdir()
    (w / "merg3r.yaml").write_text(
        f"embed:\n  descriptor: dinov2\n  descriptor_options:\n    weights: {weights}\n"
        "    image_size: 56\norder:\n  similarity: mnn\n  mnn_candidates: 6\n"
    )
    assert cli("embed", w, "--images", scene / "images") == 0
    assert cli("order", w) == 0
    group, attrs = open_zarr(w / "order" / "similarity.zarr", SimilarityGroup)
    assert attrs.representation == "graph" and "similarity" not in group.array_keys()
    scores = group["neighbor_similarity"][:]
    assert scores.shape == (24, 6) and np.all(np.diff(scores, axis=1) <= 1e-6)
    order = read_table(w / "order" / "order.parquet", OrderRow)
    assert sorted(order.column("image_id").to_pylist()) == list(range(24))

    other = tmp_path / "w2"
    assert cli("embed", other, "--images", scene / "images", "--descriptor", "tiny") == 0
    assert cli("order", other, "--similarity", "mnn") == 2
    assert "needs patch tokens" in capsys.readouterr().err


def _pseudo_video(w: Path) -> list[int]:
    """The image ids of ``order``'s pseudo-video in ``w``, in path order (outliers left out)."""
    rows = read_table(w / "order" / "order.parquet", OrderRow).to_pylist()
    ranked = sorted(rows, key=lambda r: (r["rank"] is None, r["rank"]))
    return [r["image_id"] for r in ranked if not r["is_outlier"]]


def test_partition_strategy_follows_the_backend(
    scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``partition.strategy: auto``: contiguous stretches of the pseudo-video (sliding) for the
    classical colmap backend, interleaved subsets for the simulated (and neural) backends, as
    ``merg3r run`` was given the backend or the configuration file says; said in one line and
    recorded in the manifest, and a changed backend reruns partition."""
    import json

    from merg3r_flow.partitioning.layout import windows

    w = tmp_path / "w"
    base = ["run", scene / "images", "-w", w, "--upto", "partition"]
    common = ["--set", "embed.descriptor=histogram", "--set", "partition.subset_size=10"]
    assert cli(*base, *common) == 0
    out = "".join(capsys.readouterr())
    assert "partition.strategy=sliding (from infer-subset.backend" in out
    manifest = json.loads((w / "partition" / "manifest.json").read_text())
    assert manifest["params"]["strategy"] == "sliding"
    assert manifest["device_defaults"]["strategy"] == "sliding"
    path = _pseudo_video(w)
    rows = read_table(w / "partition" / "subsets.parquet", SubsetRow).to_pylist()
    got = [
        [r["image_id"] for r in sorted(rows, key=lambda r: r["position"]) if r["subset_id"] == s]
        for s in sorted({r["subset_id"] for r in rows})
    ]
    assert got == [list(x) for x in windows(np.array(path), 10, 5)]  # consecutive stretches
    # the run is given a network-like backend: interleaved subsets, partition reruns
    assert cli(*base, *common, "--set", "infer-subset.backend=simulated") == 0
    out = "".join(capsys.readouterr())
    assert "partition.strategy=interleave" in out and "partition: done" in out
    assert (
        json.loads((w / "partition" / "manifest.json").read_text())["params"]["strategy"]
        == "interleave"
    )
    # a stage run alone reads the backend from the configuration file
    (w / "merg3r.yaml").write_text("infer-subset:\n  backend: colmap\n")
    assert cli("partition", w, "--subset-size", "10") == 0
    assert (
        json.loads((w / "partition" / "manifest.json").read_text())["params"]["strategy"]
        == "sliding"
    )
    # an explicit strategy wins over the backend's
    assert cli("partition", w, "--subset-size", "10", "--strategy", "graph") == 0
    assert (
        json.loads((w / "partition" / "manifest.json").read_text())["params"]["strategy"] == "graph"
    )


def test_partition_stride_from_the_cli(
    scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``merg3r partition --stride 2``: sliding windows over each of two strided passes
    (recorded in the manifest, a changed stride reruns); with interleaved subsets a one-line
    error naming the parameter and exit code 2, nothing written."""
    import json

    from merg3r_flow.partitioning.sliding import sliding_members

    w = tmp_path / "w"
    assert cli("run", scene / "images", "-w", w, "--upto", "order",
               "--set", "embed.descriptor=histogram") == 0  # fmt: skip
    path = _pseudo_video(w)
    args = ["partition", w, "--strategy", "sliding", "--subset-size", "10", "--overlap", "2"]
    assert cli(*args, "--stride", "2") == 0
    manifest = json.loads((w / "partition" / "manifest.json").read_text())
    assert manifest["params"]["stride"] == 2 and manifest["summary"]["stride"] == 2
    rows = read_table(w / "partition" / "subsets.parquet", SubsetRow).to_pylist()
    got = [
        sorted(r["image_id"] for r in rows if r["subset_id"] == s)
        for s in sorted({r["subset_id"] for r in rows})
    ]
    assert got == [sorted(x.tolist()) for x in sliding_members(np.array(path), 10, 2, 2)]
    assert len(got) > 2
    capsys.readouterr()
    assert cli(*args, "--stride", "1") == 0
    assert "partition: done" in "".join(capsys.readouterr())
    assert json.loads((w / "partition" / "manifest.json").read_text())["params"]["stride"] == 1
    before = (w / "partition" / "subsets.parquet").read_bytes()
    assert cli("partition", w, "--strategy", "interleave", "--stride", "2") == 2
    err = capsys.readouterr().err
    assert "stride" in err and "partition.stride=1" in err and len(err.strip().splitlines()) == 1
    for bad in ("0", "x", "2.5"):
        assert cli(*args, "--stride", bad) == 2
        err = capsys.readouterr().err
        assert (
            "stride must be an integer >= 1 or 'auto'" in err and len(err.strip().splitlines()) == 1
        )
    assert (w / "partition" / "subsets.parquet").read_bytes() == before


def test_partition_chooses_the_stride_from_the_measured_motion(
    scene: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``stride: auto`` (the default) measures the motion between pseudo-video neighbours
    from embed's features, records it and the stride it gives in the manifest, and lays the
    sliding subsets out at that stride; a target motion several steps long gives a stride
    above 1; an explicit stride wins and measures nothing."""
    import json

    from merg3r_flow.features.store import FeatureStore
    from merg3r_flow.partitioning import density
    from merg3r_flow.partitioning.sliding import sliding_members

    w = tmp_path / "w"
    assert cli("run", scene / "images", "-w", w, "--upto", "order",
               "--set", "embed.descriptor=histogram") == 0  # fmt: skip
    path = np.array(_pseudo_video(w))
    measured = density.step_motion(
        path, FeatureStore(w / "embed" / "features.zarr").features
    ).median
    assert 0 < measured < 1  # the rendered room's neighbours match
    args = ["partition", w, "--strategy", "sliding", "--subset-size", "8", "--overlap", "2"]

    def partitioned() -> tuple[dict, list[list[int]]]:
        manifest = json.loads((w / "partition" / "manifest.json").read_text())
        rows = read_table(w / "partition" / "subsets.parquet", SubsetRow).to_pylist()
        got = [
            sorted(r["image_id"] for r in rows if r["subset_id"] == s)
            for s in sorted({r["subset_id"] for r in rows})
        ]
        return manifest, got

    for target, stride in ((measured * 1.5, 1), (measured * 2.5, 2), (measured * 3.2, 3)):
        monkeypatch.setattr(density, "TARGET_MOTION", target)
        assert cli(*args, "--force") == 0
        manifest, got = partitioned()
        assert manifest["params"]["stride"] == "auto"
        assert manifest["summary"]["step_motion"] == pytest.approx(measured, abs=1e-5)
        assert manifest["summary"]["stride"] == stride
        assert got == [sorted(x.tolist()) for x in sliding_members(path, 8, 2, stride)]
    assert cli(*args, "--stride", "1") == 0
    manifest, got = partitioned()
    assert manifest["summary"]["stride"] == 1 and manifest["summary"]["step_motion"] is None
    assert got == [sorted(x.tolist()) for x in sliding_members(path, 8, 2, 1)]


def test_partition_refuses_an_unresolved_auto_strategy(tmp_path: Path) -> None:
    """The stage's run is given resolved parameters; an 'auto' that reached it is a bug of the
    caller, named as such, not a silent choice."""
    from merg3r_flow.errors import ConfigError
    from merg3r_flow.pipeline import StageContext
    from merg3r_flow.stages.partition import PartitionParams
    from merg3r_flow.stages.partition import run as run_partition
    from merg3r_flow.workspace import Workspace

    ctx = StageContext(Workspace(tmp_path / "w"), PartitionParams(), tmp_path, {})
    with pytest.raises(ConfigError, match=r"partition\.strategy is 'auto'"):
        run_partition(ctx)


def test_descriptor_options_are_recorded_with_their_defaults() -> None:
    """embed records its descriptor's options with every default filled in (as infer-subset
    does its backend's), so that a changed default reruns embed and an option written at its
    default value does not."""
    from merg3r_flow.config import params_dict
    from merg3r_flow.descriptors.registry import backend_options
    from merg3r_flow.stages.embed import EmbedParams

    plain = EmbedParams(descriptor="histogram")
    assert plain.descriptor_options == backend_options("histogram").model_dump(mode="json")
    assert plain.descriptor_options["grid"] == 4
    written = EmbedParams(descriptor="histogram", descriptor_options={"grid": 4})
    assert params_dict(written) == params_dict(plain)
    assert params_dict(EmbedParams(descriptor="histogram", descriptor_options={"grid": 2})) != (
        params_dict(plain)
    )
