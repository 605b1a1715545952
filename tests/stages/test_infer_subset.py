"""infer-subset: one unit per subset, the prediction contract, faults of a backend."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from merg3r_flow.backends import registry
from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.schemas.artifacts import SubsetPredictionGroup
from merg3r_flow.store import open_zarr


def cli(*argv: object) -> int:
    return run_cli(build_app(), [str(a) for a in argv])


@pytest.fixture()
def fake_backend(monkeypatch: pytest.MonkeyPatch) -> None:
    entry = registry.BackendEntry("tests.stages.fake_backend", "test backend")
    monkeypatch.setitem(registry.BACKENDS, "fake", entry)


@pytest.fixture(scope="module")
def partitioned(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from merg3r_flow.synth import SynthOptions, generate

    root = tmp_path_factory.mktemp("infer")
    generate(
        SynthOptions(
            scene="turntable",
            num_frames=20,
            width=64,
            height=48,
            texture_size=32,
            cloud_points=1000,
            seed=2,
        ),
        root / "data",
    )
    w = root / "w"
    assert cli("embed", w, "--images", root / "data" / "images", "--descriptor", "tiny") == 0
    assert cli("order", w) == 0
    assert cli("partition", w, "--subset-size", "8", "--overlap", "2") == 0
    return w


def _copy(w: Path, tmp_path: Path) -> Path:
    import shutil

    dst = tmp_path / "w"
    shutil.copytree(w, dst)
    return dst


def test_units_contract_and_noop(
    partitioned: Path, tmp_path: Path, fake_backend: None, capsys: pytest.CaptureFixture[str]
) -> None:
    w = _copy(partitioned, tmp_path)
    assert cli("infer-subset", w, "--backend", "fake") == 0
    subsets = sorted(p.name for p in (w / "infer-subset").iterdir() if p.is_dir())
    assert subsets == ["subset_0000", "subset_0001", "subset_0002"]
    group, attrs = open_zarr(
        w / "infer-subset" / "subset_0001" / "prediction.zarr", SubsetPredictionGroup
    )
    assert attrs.subset_id == 1 and attrs.model == "fake"
    t = group["image_ids"].shape[0]
    assert group["depth"].shape == (t, 24, 32)
    # intrinsics at original resolution undo the 0.5 resize exactly (OpenCV pixel centres)
    np.testing.assert_allclose(group["K_original"][0], [[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])
    np.testing.assert_array_equal(group["original_size"][0], [64, 48])
    capsys.readouterr()
    assert cli("infer-subset", w, "--backend", "fake") == 0
    assert "fresh, nothing to do" in capsys.readouterr().out
    # one unit fresh, another missing: the stage is not called fresh
    shutil.rmtree(w / "infer-subset" / "subset_0002")
    assert cli("infer-subset", w, "--backend", "fake", "--subset", "1") == 0
    out = capsys.readouterr().out
    assert "the selected units are fresh" in out and "2 of 3 subsets done" in out
    assert not (w / "infer-subset" / "manifest.json").exists()
    assert cli("infer-subset", w, "--backend", "fake") == 0
    assert "1 of 3 subsets ran" in capsys.readouterr().out


def test_backend_scratch_lives_in_the_unit_folder_and_is_swept(
    partitioned: Path, tmp_path: Path, fake_backend: None
) -> None:
    """A backend's temporary files go to a scratch folder inside the unit's folder (never the
    system temp folder: gigabytes of image copies at scale), gone after the unit; a killed
    run's scratch is swept by the next run."""
    w = _copy(partitioned, tmp_path)
    left = w / "infer-subset" / "subset_0001" / ".tmp.scratch.99999.0"
    left.mkdir(parents=True)
    (left / "000000.png").write_bytes(b"left by a killed run")
    assert cli("infer-subset", w, "--backend", "fake") == 0
    for k in range(3):
        unit = w / "infer-subset" / f"subset_{k:04d}"
        _group, attrs = open_zarr(unit / "prediction.zarr", SubsetPredictionGroup)
        scratch = Path(str(attrs.info["scratch_dir"]))
        assert attrs.info["scratch_exists"] == 1 and scratch.parent == unit
        assert scratch.name.startswith(".tmp.scratch.")
        assert not scratch.exists()
    assert not left.exists()
    assert not list(w.rglob(".tmp.*"))


def test_non_finite_outputs_unregister_frames(
    partitioned: Path, tmp_path: Path, fake_backend: None
) -> None:
    w = _copy(partitioned, tmp_path)
    (w / "merg3r.yaml").write_text(
        "infer-subset:\n  backend: fake\n  backend_options:\n    nan_frames: [1, 3]\n"
    )
    assert cli("infer-subset", w, "--subset", "0") == 0
    group, attrs = open_zarr(
        w / "infer-subset" / "subset_0000" / "prediction.zarr", SubsetPredictionGroup
    )
    reg = group["registered"][:]
    assert not reg[1] and not reg[3] and reg[0] and reg[2]
    assert attrs.info["non_finite_frames"] == 2
    assert np.all(group["depth"][1] == 0) and np.all(group["confidence"][3] == 0)
    assert np.all(np.isnan(group["K_original"][1]))


def test_failed_subset_is_reported(
    partitioned: Path, tmp_path: Path, fake_backend: None, capsys: pytest.CaptureFixture[str]
) -> None:
    w = _copy(partitioned, tmp_path)
    (w / "merg3r.yaml").write_text(
        "infer-subset:\n  backend: fake\n  backend_options:\n    fail: true\n"
    )
    assert cli("infer-subset", w) == 2
    err = capsys.readouterr().err
    assert "3 of 3 subsets failed" in err and "fake backend failure" in err
    assert cli("infer-subset", w, "--subset", "7") == 2
    assert "subset 7 does not exist" in capsys.readouterr().err


def test_unknown_backend_and_options(
    partitioned: Path, tmp_path: Path, fake_backend: None, capsys: pytest.CaptureFixture[str]
) -> None:
    w = _copy(partitioned, tmp_path)
    assert cli("infer-subset", w, "--backend", "nosuch") == 2
    assert "unknown geometry backend 'nosuch'; valid names:" in capsys.readouterr().err
    (w / "merg3r.yaml").write_text(
        "infer-subset:\n  backend: fake\n  backend_options:\n    colour: red\n"
    )
    assert cli("infer-subset", w) == 2
    assert "invalid option 'colour' for geometry backend 'fake'" in capsys.readouterr().err


class _TinyPi3:
    """A Pi3-format network with one parameter (the depth of a fronto-parallel plane)."""

    @staticmethod
    def build() -> object:
        import torch

        class Net(torch.nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.plane = torch.nn.Parameter(torch.tensor(1.0))

            def forward(self, imgs: torch.Tensor) -> dict[str, torch.Tensor]:
                _, t, _, h, w = imgs.shape
                f = 0.9 * w
                v, u = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
                z = 2.0 * self.plane * torch.ones(h, w)
                pts = torch.stack([(u - (w - 1) / 2) / f * z, (v - (h - 1) / 2) / f * z, z], -1)
                poses = torch.eye(4).repeat(1, t, 1, 1)
                poses[0, :, 0, 3] = 0.1 * torch.arange(t)
                return {
                    "camera_poses": poses,
                    "local_points": pts.expand(1, t, h, w, 3),
                    "conf": torch.full((1, t, h, w, 1), 3.0),
                    "points": torch.zeros(1, t, h, w, 3),  # not read: never leaves the device
                }

        return Net()


def test_a_neural_model_loads_once_per_worker(
    partitioned: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """`infer-subset` over three subsets in one process builds the network and reads its
    weights once, hashes the weights file once per process (also after an option change that
    rebuilds the backend), and says so on stderr."""
    pytest.importorskip("torch")
    safetensors_torch = pytest.importorskip("safetensors.torch")
    from merg3r_flow import hashing
    from merg3r_flow.backends import neural_common, pi3

    w = _copy(partitioned, tmp_path)
    weights = tmp_path / "tiny.safetensors"
    safetensors_torch.save_file(
        {k: v.detach().clone() for k, v in _TinyPi3.build().state_dict().items()}, weights
    )
    builds: list[int] = []
    hashed: list[Path] = []
    real_hash = hashing.hash_file

    def build(self: object) -> object:
        builds.append(1)
        return _TinyPi3.build()

    def hash_file(path: Path) -> str:
        hashed.append(Path(path))
        return real_hash(path)

    monkeypatch.setattr(pi3.Backend, "build_model", build)
    monkeypatch.setattr(hashing, "hash_file", hash_file)
    monkeypatch.setattr(registry, "_SHARED", {})
    monkeypatch.setattr(neural_common, "_WEIGHT_HASHES", {})
    config = "infer-subset:\n  backend: pi3\n  backend_options:\n    variant: pi3\n"
    config += f"    weights: {weights}\n    pixel_limit: {{}}\n"
    (w / "merg3r.yaml").write_text(config.format(3000))
    capsys.readouterr()
    assert cli("infer-subset", w) == 0
    err = capsys.readouterr().err
    assert len(builds) == 1 and err.count("pi3: loaded weights") == 1
    group, attrs = open_zarr(
        w / "infer-subset" / "subset_0002" / "prediction.zarr", SubsetPredictionGroup
    )
    assert group["registered"][:].all() and attrs.weights_hash == real_hash(weights)
    assert attrs.info["weights"] == str(weights)
    # another option: a new backend (one more build), the same file: not hashed again
    (w / "merg3r.yaml").write_text(config.format(2000))
    assert cli("infer-subset", w) == 0
    assert len(builds) == 2 and sum(p == weights for p in hashed) == 1


def test_a_changed_backend_default_reruns_the_subsets(
    partitioned: Path, tmp_path: Path, fake_backend: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The manifests record the backend's options with every default filled in: an option
    given at its default value reruns nothing, and a new release's changed default reruns the
    subsets (a comparison of only the options the user wrote would keep them)."""
    from tests.stages import fake_backend as fake

    w = _copy(partitioned, tmp_path)
    (w / "merg3r.yaml").write_text("infer-subset:\n  backend: fake\n")
    assert cli("infer-subset", w) == 0
    before = (w / "infer-subset" / "manifest.json").read_text()
    assert '"scale": 0.5' in before and '"fail": false' in before
    given = "infer-subset:\n  backend: fake\n  backend_options:\n    scale: 0.5\n"
    (w / "merg3r.yaml").write_text(given)
    assert cli("infer-subset", w) == 0
    assert (w / "infer-subset" / "manifest.json").read_text() == before  # fresh: not rerun

    class NextRelease(fake.Options):  # the same options, one default changed
        scale: float = 0.25

    monkeypatch.setattr(fake, "Options", NextRelease)
    (w / "merg3r.yaml").write_text("infer-subset:\n  backend: fake\n")
    assert cli("infer-subset", w) == 0
    after = (w / "infer-subset" / "manifest.json").read_text()
    assert '"scale": 0.25' in after and after != before
