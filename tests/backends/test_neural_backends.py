"""The ``vggt`` and ``pi3`` adapters end to end, with the network replaced by a small fake
module that returns native-format outputs computed from a known scene (the official packages
are not on PyPI, so they cannot be installed here)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from merg3r_flow.backends import neural_common as nc
from merg3r_flow.backends import pi3, vggt
from merg3r_flow.backends.base import SubsetInput, affine3, intrinsics_to_original
from merg3r_flow.backends.registry import create_backend
from merg3r_flow.errors import ConfigError, InputError

torch = pytest.importorskip("torch")

K_ORIG = np.array([[150.0, 0.0, 79.5], [0.0, 140.0, 59.5], [0.0, 0.0, 1.0]])  # 160 x 120
PLANE_Z = 6.0  # the scene: the world plane z = 6


def _cameras(t: int) -> np.ndarray:
    rot = Rotation.from_euler("xyz", [[0.05 * i, -0.04 * i, 0.03 * i] for i in range(t)])
    P = np.zeros((t, 3, 4))
    P[:, :, :3] = rot.as_matrix()
    P[:, :, 3] = [[0.3 * i, -0.1 * i, 0.2 * i] for i in range(t)]
    return P


def _plane_depth(P: np.ndarray, K: np.ndarray, h: int, w: int) -> np.ndarray:
    """z-depth [h, w] of the plane z = PLANE_Z seen by camera P [3, 4] with intrinsics K."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # camera frame, z = 1
    R, t = P[:, :3], P[:, 3]
    centre = -R.T @ t
    d_world = rays @ R  # R^T ray
    s = (PLANE_Z - centre[2]) / d_world[..., 2]
    return s  # rays have z = 1, so the ray parameter is the z-depth


def _subset(tmp_path: Path, sizes: list[tuple[int, int]]) -> SubsetInput:
    rng = np.random.default_rng(0)
    paths = []
    for i, (w, h) in enumerate(sizes):
        p = tmp_path / f"im {i}.png"
        Image.fromarray(rng.integers(0, 200, (h, w, 3), dtype=np.uint8)).save(p)
        paths.append(p)
    return SubsetInput(
        subset_id=0,
        image_ids=np.arange(len(sizes)),
        paths=tuple(paths),
        sizes=np.array(sizes),
        names=tuple(p.name for p in paths),
        dataset_root=tmp_path,
    )


class FakePi3(torch.nn.Module):
    """Pi3-format outputs of the known scene for frames resized 160x120 -> 168x112."""

    def __init__(self, P: np.ndarray, nan_frame: int | None = None) -> None:
        super().__init__()
        self.P, self.nan_frame = P, nan_frame
        self.calls: list[tuple[int, ...]] = []

    def forward(self, imgs: torch.Tensor) -> dict[str, torch.Tensor]:
        self.calls.append(tuple(imgs.shape))
        assert float(imgs.min()) >= 0.0 and float(imgs.max()) <= 1.0
        _, t, _, h, w = imgs.shape
        A = np.array([[168 / 160, 0, (168 / 160 - 1) / 2], [0, 112 / 120, (112 / 120 - 1) / 2]])
        K = affine3(A) @ K_ORIG
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        pts, poses = [], []
        for i in range(t):
            z = _plane_depth(self.P[i], K, h, w)
            pts.append(np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1))
            c2w = np.eye(4)
            c2w[:3, :3] = self.P[i, :, :3].T
            c2w[:3, 3] = -self.P[i, :, :3].T @ self.P[i, :, 3]
            poses.append(c2w)
        poses_a = np.stack(poses)
        if self.nan_frame is not None:
            poses_a[self.nan_frame] = np.nan
        conf = np.full((t, h, w, 1), 3.0)
        conf[:, :10] = -4.0  # low-confidence top rows
        f = torch.float32
        return {
            "camera_poses": torch.tensor(poses_a[None], dtype=f),
            "local_points": torch.tensor(np.stack(pts)[None], dtype=f),
            "conf": torch.tensor(conf[None], dtype=f),
        }


class FakeVGGT(torch.nn.Module):
    """VGGT-format outputs of the known scene for frames whose prediction intrinsics are K."""

    def __init__(self, P: np.ndarray, K: np.ndarray) -> None:
        super().__init__()
        self.P, self.K = P, K
        self.images: np.ndarray | None = None

    def forward(self, imgs: torch.Tensor) -> dict[str, torch.Tensor]:
        self.images = imgs.numpy()
        _, t, _, h, w = imgs.shape
        quat = Rotation.from_matrix(self.P[:, :, :3]).as_quat()  # xyzw
        fov_h = 2 * np.arctan((h / 2) / self.K[1, 1])
        fov_w = 2 * np.arctan((w / 2) / self.K[0, 0])
        enc = np.concatenate(
            [self.P[:, :, 3], quat, np.full((t, 1), fov_h), np.full((t, 1), fov_w)], 1
        )
        depth = np.stack([_plane_depth(self.P[i], self.K, h, w) for i in range(t)])
        logit = np.linspace(-2, 2, h * w).reshape(h, w)
        f = torch.float32
        return {
            "pose_enc": torch.tensor(enc[None], dtype=f),
            "depth": torch.tensor(depth[None, ..., None], dtype=f),
            "depth_conf": torch.tensor(
                np.broadcast_to(1 + np.exp(logit), (1, t, h, w)).copy(), dtype=f
            ),
        }


def test_pi3_predict_end_to_end(tmp_path: Path) -> None:
    t = 3
    P = _cameras(t)
    subset = _subset(tmp_path, [(160, 120)] * t)
    fake = FakePi3(P, nan_frame=2)
    options = pi3.Options(pixel_limit=20000, min_confidence=0.1, estimate_principal_point=True)
    pred = pi3.Backend(options, model=fake).predict(subset, device="cpu")
    pred.validate(t)
    assert fake.calls == [(1, t, 3, 112, 168)]
    np.testing.assert_array_equal(pred.registered, [True, True, False])
    A = np.array([[168 / 160, 0, (168 / 160 - 1) / 2], [0, 112 / 120, (112 / 120 - 1) / 2]])
    np.testing.assert_allclose(pred.pred_from_orig, np.stack([A] * t), atol=1e-12)
    np.testing.assert_allclose(pred.cam_from_world[:2], P[:2], atol=1e-5)
    np.testing.assert_allclose(pred.K[:2], np.stack([affine3(A) @ K_ORIG] * 2), atol=1e-3)
    K_orig = intrinsics_to_original(pred.K[:2], pred.pred_from_orig[:2])
    np.testing.assert_allclose(K_orig, np.stack([K_ORIG] * 2), atol=1e-3)
    for i in range(2):
        truth = _plane_depth(P[i], affine3(A) @ K_ORIG, 112, 168)
        np.testing.assert_allclose(pred.depth[i, 10:], truth[10:], rtol=1e-5)
    assert np.all(pred.depth[:, :10] == 0) and np.all(pred.confidence[:, :10] == 0)
    np.testing.assert_allclose(pred.confidence[:2, 10:], 1 / (1 + np.exp(-3.0)), rtol=1e-6)
    assert np.all(pred.depth[2] == 0) and np.all(pred.confidence[2] == 0)
    assert pred.model == "pi3:pi3x" and pred.version == "injected"


@pytest.mark.parametrize(
    ("mode", "size", "A"),
    [
        # 120x160 -> 252x336, 42 rows cropped from the top
        ("crop", (120, 160), [[2.1, 0, 0.55], [0, 2.1, 0.55 - 42]]),
        # 160x120 -> 252x196, 28 rows of padding on top
        (
            "pad",
            (160, 120),
            [[252 / 160, 0, (252 / 160 - 1) / 2], [0, 196 / 120, (196 / 120 - 1) / 2 + 28]],
        ),
    ],
)
def test_vggt_predict_end_to_end(
    tmp_path: Path, mode: str, size: tuple[int, int], A: list[list[float]]
) -> None:
    t = 3
    P = _cameras(t)
    A_ = np.array(A)
    K_pred = affine3(A_) @ np.array(
        [[150.0, 0, (size[0] - 1) / 2], [0, 140.0, (size[1] - 1) / 2], [0, 0, 1]]
    )
    fake = FakeVGGT(P, K_pred)
    subset = _subset(tmp_path, [size] * t)
    options = vggt.Options(mode=mode, image_size=252, min_confidence=0.5)
    pred = vggt.Backend(options, model=fake).predict(subset, device="cpu")
    pred.validate(t)
    assert fake.images is not None and fake.images.shape == (1, t, 3, 252, 252)
    np.testing.assert_array_equal(pred.registered, True)
    np.testing.assert_allclose(pred.pred_from_orig, np.stack([A_] * t), atol=1e-12)
    np.testing.assert_allclose(pred.cam_from_world, P, atol=1e-5)
    np.testing.assert_allclose(pred.K[:, 0, 0], K_pred[0, 0], rtol=1e-5)
    np.testing.assert_allclose(pred.K[:, 1, 1], K_pred[1, 1], rtol=1e-5)
    np.testing.assert_allclose(pred.K[:, :2, 2], [[126.0, 126.0]] * t)  # VGGT's (W/2, H/2)
    conf = np.exp(np.linspace(-2, 2, 252 * 252).reshape(252, 252))
    keep = conf > 0.5
    if mode == "pad":
        assert np.all(fake.images[0, :, :, :28] == 1.0)  # white padding, as VGGT pads
        assert np.all(fake.images[0, :, :, 224:] == 1.0)
        assert fake.images[0, :, :, 28:224].mean() < 0.9
        keep[:28] = False
        keep[224:] = False
    for i in range(t):
        truth = _plane_depth(P[i], K_pred, 252, 252)
        np.testing.assert_allclose(pred.depth[i][keep], truth[keep], rtol=1e-5)
        np.testing.assert_allclose(pred.confidence[i][keep], conf[keep], rtol=1e-4)
        assert np.all(pred.depth[i][~keep] == 0) and np.all(pred.confidence[i][~keep] == 0)


def test_vggt_batches_unequal_sizes(tmp_path: Path) -> None:
    subset = _subset(tmp_path, [(160, 120), (120, 160)])
    backend = vggt.Backend(vggt.Options(image_size=252))
    la = backend.layouts(subset)
    assert [x.canvas_size for x in la] == [(252, 252), (252, 252)]
    assert la[0].offset == (0, 28) and la[1].offset == (0, -42)
    images = nc.load_frames(subset, la, "bicubic")
    assert images.shape == (2, 3, 252, 252)
    assert np.all(images[0, :, :28] == 1.0) and np.all(images[0, :, 224:] == 1.0)


def test_catalogue_size_mismatch_is_an_input_error(tmp_path: Path) -> None:
    subset = _subset(tmp_path, [(160, 120)])
    wrong = SubsetInput(0, subset.image_ids, subset.paths, np.array([[100, 80]]), subset.names,
                        tmp_path)  # fmt: skip
    with pytest.raises(InputError, match="catalogue"):
        pi3.Backend(pi3.Options(pixel_limit=20000), model=FakePi3(_cameras(1))).predict(
            wrong, device="cpu"
        )


def _tiny_safetensors(path: Path) -> Path:
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(path))
    return path


@pytest.mark.parametrize(
    ("module", "package", "hint"),
    [(vggt, "vggt", "facebookresearch/vggt"), (pi3, "pi3", "yyfz/Pi3")],
)
def test_missing_package_names_the_install(tmp_path: Path, module, package: str, hint: str) -> None:
    import importlib.util

    if importlib.util.find_spec(package) is not None:
        pytest.skip(f"{package} is installed")
    weights = _tiny_safetensors(tmp_path / "model.safetensors")
    subset = _subset(tmp_path, [(160, 120)])
    backend = module.Backend(module.Options(weights=weights))
    with pytest.raises(ConfigError, match=f"pip install git\\+https://github.com/{hint}"):
        backend.predict(subset, device="cpu")


def test_missing_weights_say_how_to_get_them(tmp_path: Path) -> None:
    subset = _subset(tmp_path, [(160, 120)])
    with pytest.raises(InputError, match="do not exist"):
        vggt.Backend(vggt.Options(weights=tmp_path / "nope.safetensors")).predict(subset, "cpu")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"holds no model\.safetensors"):
        pi3.Backend(pi3.Options(weights=tmp_path / "empty")).predict(subset, "cpu")
    with pytest.raises(InputError, match="hf download facebook/VGGT-1B"):
        vggt.Backend(vggt.Options(cache_dir=tmp_path / "empty")).predict(subset, "cpu")
    with pytest.raises(InputError, match="hf download yyfz233/Pi3 model"):
        pi3.Backend(pi3.Options(variant="pi3", cache_dir=tmp_path / "empty")).predict(subset)


def test_weights_from_folder_file_and_hub_cache(tmp_path: Path) -> None:
    folder = tmp_path / "w"
    folder.mkdir()
    f = _tiny_safetensors(folder / "model.safetensors")
    assert nc.resolve_weights(folder, "x/y", "vggt", "") == f
    assert nc.resolve_weights(f, "x/y", "vggt", "") == f
    snap = tmp_path / "hub" / "models--facebook--VGGT-1B" / "snapshots" / "abc123"
    snap.mkdir(parents=True)
    (snap.parents[1] / "refs").mkdir()
    (snap.parents[1] / "refs" / "main").write_text("abc123")
    cached = _tiny_safetensors(snap / "model.safetensors")
    got = nc.resolve_weights(None, "facebook/VGGT-1B", "vggt", "", cache_dir=tmp_path / "hub")
    assert got == cached


def test_state_dict_loading_is_safe_and_strict(tmp_path: Path) -> None:
    net = torch.nn.Linear(2, 3)
    pt = tmp_path / "model.pt"
    torch.save({"model": net.state_dict()}, pt)
    state = nc.load_state_dict(pt, "pi3")
    other = torch.nn.Linear(2, 3)
    nc.apply_state_dict(other, state, pt, "pi3")
    assert torch.equal(other.weight, net.weight)
    with pytest.raises(InputError, match="do not match"):
        nc.apply_state_dict(torch.nn.Linear(2, 3), {"weight": state["weight"]}, pt, "pi3")
    with pytest.raises(InputError, match="do not match"):
        nc.apply_state_dict(torch.nn.Linear(2, 4), state, pt, "pi3")
    nc.apply_state_dict(other, {**state, "extra.w": torch.zeros(1)}, pt, "pi3", ("extra",))
    with pytest.raises(InputError, match="1 unexpected keys"):  # outside the allowed modules
        nc.apply_state_dict(other, {**state, "extras.w": torch.zeros(1)}, pt, "pi3", ("extra",))
    pickle = tmp_path / "bad.pt"
    torch.save({"model": object()}, pickle)  # not loadable with weights_only=True
    with pytest.raises(InputError, match="cannot be read"):
        nc.load_state_dict(pickle, "pi3")


def test_registry_and_options() -> None:
    backend = create_backend("vggt", {"mode": "pad", "image_size": 252})
    assert backend.name == "vggt"
    assert create_backend("pi3", {"variant": "pi3"}).hub_repo == "yyfz233/Pi3"  # type: ignore[attr-defined]
    with pytest.raises(ConfigError):
        create_backend("vggt", {"image_size": 250})
    with pytest.raises(ConfigError):
        create_backend("pi3", {"bogus": 1})
    with pytest.raises(ConfigError, match="CUDA"):
        nc.autocast_dtype("cpu", "bfloat16")
    assert nc.autocast_dtype("cpu", "auto") is None


@pytest.mark.parametrize(
    ("capability", "expected"),
    [((7, 0), "float16"), ((7, 5), "float16"), ((8, 0), "bfloat16"), ((9, 0), "bfloat16")],
)
def test_auto_precision_follows_the_requested_devices_capability(
    monkeypatch: pytest.MonkeyPatch, capability: tuple[int, int], expected: str
) -> None:
    """`auto` asks the requested device (not the current one) for its compute capability:
    bfloat16 from 8.0 (Ampere), float16 below (V100, T4, where bf16 is emulated) even though
    torch.cuda.is_bf16_supported() says True there; explicit choices are kept."""
    asked: list[object] = []

    def capability_of(device: object) -> tuple[int, int]:
        asked.append(device)
        return capability if str(device) == "cuda:1" else (9, 0)

    monkeypatch.setattr(torch.cuda, "get_device_capability", capability_of)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    assert nc.autocast_dtype("cuda:1", "auto") == getattr(torch, expected)
    assert [str(d) for d in asked] == ["cuda:1"]
    assert nc.autocast_dtype("cuda:1", "float16") == torch.float16
    assert nc.autocast_dtype("cuda:1", "bfloat16") == torch.bfloat16
    assert nc.autocast_dtype("cuda:1", "float32") is None


def test_only_the_outputs_the_contract_reads_leave_the_device() -> None:
    class Net(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
            return {
                "a": x.sum(dim=2),
                "b": x[:, :, :1].to(torch.float64),
                "big": x.repeat(1, 4, 1, 1, 1),
            }

    images = np.random.default_rng(0).random((2, 3, 8, 6), dtype=np.float32)
    out = nc.run_model(Net(), images, "cpu", "auto", keep=("b", "a", "absent"))
    assert list(out) == ["b", "a"]
    assert out["b"].dtype == np.float32 and out["b"].shape == (1, 2, 1, 8, 6)
    assert set(nc.run_model(Net(), images, "cpu", "auto")) == {"a", "b", "big"}
    assert pi3.Backend.output_keys == ("camera_poses", "local_points", "conf")
    assert vggt.Backend.output_keys == ("pose_enc", "depth", "depth_conf")


def test_weights_are_hashed_once_per_file_version(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from merg3r_flow import hashing

    calls: list[Path] = []
    real = hashing.hash_file
    monkeypatch.setattr(hashing, "hash_file", lambda p: calls.append(p) or real(p))
    monkeypatch.setattr(nc, "_WEIGHT_HASHES", {})
    f = tmp_path / "w.safetensors"
    f.write_bytes(b"one")
    first = nc.weights_hash(f)
    assert nc.weights_hash(tmp_path / "." / "w.safetensors") == first and len(calls) == 1
    f.write_bytes(b"other content")  # replaced: new size and mtime
    assert nc.weights_hash(f) != first and len(calls) == 2
