"""Descriptor backends, registry, streaming driver, dinov2 loading and MNN re-scoring."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from merg3r_flow.descriptors import backend_names, compute_descriptors, create_backend
from merg3r_flow.descriptors.driver import fit_sample_indices
from merg3r_flow.descriptors.rescore import mnn_patch_score, rescore_candidates
from merg3r_flow.descriptors.vlad import kmeans, vlad
from merg3r_flow.errors import ConfigError, InputError


def _scene(seed: int, h: int = 96, w: int = 128) -> np.ndarray:
    """A random blocky colour pattern (stands for one 'place')."""
    import cv2

    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)


def _shifted(image: np.ndarray, dx: int) -> np.ndarray:
    return np.roll(image, dx, axis=1)


def _check_similarity(backend_name: str, **options: object) -> None:
    backend = create_backend(backend_name, options)
    places = [_scene(s) for s in (1, 2, 3)]
    views = [_shifted(p, 3) for p in places]
    if backend.needs_fit:
        backend.fit(places + views)
    a = backend.describe(places)
    b = backend.describe(views)
    assert a.shape == (3, backend.dimension) and a.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
    sim = a @ b.T
    for i in range(3):  # each place is closest to its own slightly moved view
        assert sim[i, i] > max(sim[i, j] for j in range(3) if j != i)
    np.testing.assert_array_equal(a, backend.describe(places))  # deterministic


@pytest.mark.parametrize("name", ["tiny", "histogram"])
def test_classic_backends(name: str) -> None:
    _check_similarity(name)


def test_tiny_image_upsampled() -> None:
    backend = create_backend("histogram")
    d = backend.describe([np.full((3, 2, 3), 7, np.uint8), _scene(1)])
    assert d.shape == (2, backend.dimension) and np.isfinite(d).all()


def test_aliked_vlad_backend() -> None:
    _check_similarity("aliked-vlad", clusters=8, max_keypoints=128, max_side=128)


def test_local_vlad_aggregates_the_stored_local_features(tmp_path: Path) -> None:
    """local-vlad describes images from embed's store (no second extraction): unit rows, each
    place closest to its own moved view, deterministic; too few features is a clear error."""
    from merg3r_flow.features import FeatureOptions
    from merg3r_flow.features.store import FeatureStore, write_features

    places = [_scene(s, 192, 256) for s in (1, 2, 3)]
    images = places + [_shifted(p, 5) for p in places]
    files = []
    for i, im in enumerate(images):
        Image.fromarray(im).save(tmp_path / f"{i}.png")
        files.append((i, tmp_path / f"{i}.png"))
    write_features(tmp_path / "f.zarr", files, FeatureOptions(name="sift", max_keypoints=256))
    store = FeatureStore(tmp_path / "f.zarr")
    backend = create_backend("local-vlad", {"clusters": 8})
    dim = backend.dimension(store.attrs.descriptor_dim)
    assert dim == 8 * 128
    out = np.zeros((6, dim), np.float32)
    backend.describe_store(store, out)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5)
    sim = out[:3] @ out[3:].T
    for i in range(3):
        assert sim[i, i] > max(sim[i, j] for j in range(3) if j != i)
    again = np.zeros_like(out)
    create_backend("local-vlad", {"clusters": 8}).describe_store(store, again)
    np.testing.assert_array_equal(out, again)
    with pytest.raises(ConfigError, match="codewords of local-vlad"):
        options = {"clusters": 64, "fit_descriptors_per_image": 8}  # 48 samples
        create_backend("local-vlad", options).describe_store(store, np.zeros((6, 64 * 128)))


def test_aliked_vlad_codebook_deterministic() -> None:
    imgs = [_scene(s) for s in (4, 5)]
    codebooks = []
    for _ in range(2):
        b = create_backend("aliked-vlad", {"clusters": 4, "max_keypoints": 64})
        b.fit(imgs)
        codebooks.append(b.codebook)
    np.testing.assert_array_equal(codebooks[0], codebooks[1])
    b = create_backend("aliked-vlad")
    with pytest.raises(RuntimeError, match="before fit"):
        b.describe(imgs)


def test_kmeans_and_vlad_known_answer() -> None:
    rng = np.random.default_rng(0)
    centres = np.array([[5.0, 0.0], [-5.0, 0.0], [0.0, 5.0]], np.float32)
    x = np.concatenate([c + 0.1 * rng.standard_normal((50, 2)) for c in centres]).astype("f4")
    found = kmeans(x, 3, 10, seed=1)
    for c in centres:
        assert np.min(np.linalg.norm(found - c, axis=1)) < 0.1
    codebook = np.array([[0.0, 0.0], [10.0, 0.0]], np.float32)
    v = vlad(np.array([[1.0, 0.0], [9.0, 1.0]], np.float32), codebook)
    # residuals (1, 0) and (-1, 1): signed sqrt, per-word unit norm, then /sqrt(2)
    expected = np.array([1.0, 0.0, -1.0, 1.0]) / np.array([1, 1, np.sqrt(2), np.sqrt(2)])
    np.testing.assert_allclose(v, expected / np.sqrt(2), atol=1e-6)


def test_registry_errors() -> None:
    assert backend_names() == ["aliked-vlad", "dinov2", "histogram", "local-vlad", "tiny"]
    with pytest.raises(ConfigError, match=r"unknown descriptor backend 'nope'.*aliked-vlad"):
        create_backend("nope")
    with pytest.raises(ConfigError, match="'side'"):
        create_backend("tiny", {"side": 1})
    with pytest.raises(ConfigError, match="'colour'"):
        create_backend("histogram", {"colour": True})
    with pytest.raises(ConfigError, match="device"):
        create_backend("aliked-vlad", {"device": "tpu"})


def test_driver_streams_in_batches(tmp_path: Path) -> None:
    paths = []
    for s in range(5):
        p = tmp_path / f"{s}.png"
        Image.fromarray(_scene(s)).save(p)
        paths.append(p)
    backend = create_backend("tiny")
    seen: list[int] = []
    calls: list[int] = []
    describe = backend.describe

    def spy(images):  # records batch sizes
        calls.append(len(images))
        return describe(images)

    backend.describe = spy  # type: ignore[method-assign]
    out = compute_descriptors(paths, backend, batch_size=2, progress=lambda d, n: seen.append(d))
    assert calls == [2, 2, 1] and seen == [2, 4, 5]
    expected = describe([_scene(s) for s in range(5)])
    np.testing.assert_allclose(out, expected, atol=1e-6)
    target = np.zeros((5, backend.dimension), np.float32)
    assert compute_descriptors(paths, backend, out=target) is target
    with pytest.raises(ConfigError, match="shape"):
        compute_descriptors(paths, backend, out=np.zeros((4, 3), np.float32))


def test_fit_sample_indices() -> None:
    assert fit_sample_indices(3, 10) == [0, 1, 2]
    assert fit_sample_indices(100, 5) == [0, 25, 50, 74, 99]


def test_dinov2_missing_weights(tmp_path: Path) -> None:
    pytest.importorskip("transformers")
    with pytest.raises(InputError, match="huggingface-cli download"):
        create_backend("dinov2", {"weights": str(tmp_path / "absent")})
    with pytest.raises(InputError, match="not available offline"):
        create_backend("dinov2", {"weights": "nobody/no-such-dinov2-model"})
    (tmp_path / "pickled").mkdir()
    (tmp_path / "pickled" / "config.json").write_text("{}")
    (tmp_path / "pickled" / "pytorch_model.bin").write_bytes(b"x")
    with pytest.raises(InputError, match="safetensors"):
        create_backend("dinov2", {"weights": str(tmp_path / "pickled")})


def test_dinov2_random_init_model(tmp_path: Path, tiny_dinov2: Path) -> None:
    folder = tiny_dinov2
    backend = create_backend("dinov2", {"weights": str(folder), "image_size": 56})
    assert backend.dimension == 32
    imgs = [_scene(1), _scene(2, 64, 64)]
    d = backend.describe(imgs)
    assert d.shape == (2, 32) and d.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(d, backend.describe(imgs))
    tokens = backend.tokens(imgs)
    assert tokens.shape == (2, 16, 32)
    with pytest.raises(ConfigError, match="multiple of the patch size"):
        create_backend("dinov2", {"weights": str(folder), "image_size": 50})

    paths = []
    for s in range(3):
        p = tmp_path / f"{s}.png"
        Image.fromarray(_scene(s)).save(p)
        paths.append(p)
    neighbors = np.array([[1, 2], [0, -1], [0, 1]])
    gsim = np.full((3, 2), 0.5, np.float32)
    scores = rescore_candidates(paths, neighbors, gsim, backend, alpha=0.7, batch_size=2)
    assert scores.shape == (3, 2) and np.isnan(scores[1, 1])
    valid = scores[~np.isnan(scores)]
    assert np.all(valid >= 0.35 - 1e-6) and np.all(valid <= 0.65 + 1e-6)


def test_mnn_patch_score_known_answer() -> None:
    eye = np.eye(4, dtype=np.float32)
    assert mnn_patch_score(eye, eye) == 1.0
    assert mnn_patch_score(eye, eye[[0, 0, 0, 0]]) == 0.25
    assert mnn_patch_score(eye, -eye, min_cosine=0.5) == 0.0
    assert mnn_patch_score(eye[:0], eye) == 0.0
