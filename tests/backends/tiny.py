"""Helpers of the whole-network backend tests."""

from __future__ import annotations

from pathlib import Path

from merg3r_flow.cli.app import build_app, run_cli


def cli(*argv: object) -> int:
    """``merg3r ARGV`` in this process; its exit code."""
    return run_cli(build_app(), [str(a) for a in argv])


def tiny_subset(folder: Path, t: int) -> object:
    """A SubsetInput of ``t`` random 64x48 images written into ``folder``."""
    import numpy as np
    from PIL import Image

    from merg3r_flow.backends.base import SubsetInput

    rng = np.random.default_rng(0)
    paths = []
    for i in range(t):
        p = folder / f"{i}.png"
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(p)
        paths.append(p)
    return SubsetInput(
        subset_id=0, image_ids=np.arange(t), paths=tuple(paths), sizes=np.array([[64, 48]] * t),
        names=tuple(p.name for p in paths), dataset_root=folder,
    )  # fmt: skip


def infer_subset_with(
    partitioned: Path, folder: Path, backend: str, options: dict, weights: Path
) -> list[tuple[object, object]]:
    """Run ``merg3r infer-subset --subset all`` with ``backend`` on a copy of ``partitioned``
    and check what every real-network run must give: exit 0, at least two subsets, the model
    loaded once (one "loaded weights" line on stderr), and per subset the contract's dtypes and
    shapes, the weights file's hash and path, the original image sizes, orthonormal rotations
    of the registered frames. Returns each subset's (group, attrs)."""
    import contextlib
    import io
    import shutil

    import numpy as np

    from merg3r_flow.hashing import hash_file
    from merg3r_flow.schemas.artifacts import SubsetPredictionGroup
    from merg3r_flow.store import open_zarr

    w = folder / "w"
    shutil.copytree(partitioned, w)
    lines = "".join(f"    {k}: {v}\n" for k, v in {**options, "weights": weights}.items())
    (w / "merg3r.yaml").write_text(
        f"infer-subset:\n  backend: {backend}\n  backend_options:\n{lines}"
    )
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = cli("infer-subset", w, "--subset", "all")
    assert code == 0, err.getvalue()[-2000:]
    assert err.getvalue().count(f"{backend}: loaded weights") == 1
    units = sorted((w / "infer-subset").glob("subset_*"))
    assert len(units) >= 2
    digest = hash_file(weights)
    out = []
    for unit in units:
        group, attrs = open_zarr(unit / "prediction.zarr", SubsetPredictionGroup)
        t = group["image_ids"].shape[0]
        assert attrs.weights_hash == digest and attrs.info["weights"] == str(weights)
        assert group["depth"].dtype == np.float32 and group["confidence"].dtype == np.float32
        assert group["registered"].dtype == bool and group["depth"].shape[0] == t
        assert group["cam_from_world"].shape == (t, 3, 4) and group["K"].shape == (t, 3, 3)
        np.testing.assert_array_equal(group["original_size"][:], [[64, 48]] * t)
        R = group["cam_from_world"][:][group["registered"][:]][:, :, :3]
        eye = np.broadcast_to(np.eye(3), R.shape)
        np.testing.assert_allclose(R @ R.transpose(0, 2, 1), eye, atol=1e-4)
        out.append((group, attrs))
    return out


def random_features(count: int, seed: int = 0) -> list[object]:
    """``count`` Features of 20 random keypoints (x, y in [0, 60) px) with 128-d random
    descriptors, of a 64x48 image each: enough for a COLMAP database round trip."""
    import numpy as np

    from merg3r_flow.features.base import Features

    rng = np.random.default_rng(seed)
    return [
        Features(
            rng.uniform(0, 60, (20, 2)).astype(np.float32),
            rng.uniform(0, 1, (20, 128)).astype(np.float32),
            np.ones(20, np.float32),
            (64, 48),
        )
        for _ in range(count)
    ]
