"""The ``vggt`` backend through the real upstream network (random weights), where the official
package is installed; skipped otherwise (as in CI: it is not on PyPI).

Exercised upstream: facebookresearch/vggt at commit 44b3afbd1869d8bde4894dd8ea1e293112dd5eba
(2025-10-11, "Update README.md"; its ``vggt/`` package taken from a fork whose later commits do
not touch it, because the official repository's snapshot is larger than the development
machine may fetch), installed with ``pip install --no-deps`` plus ``einops``.

What the tests check, with VGGT-1B built at its one size and run on a few frames at a small
``image_size`` on the CPU:
- the weights rule against the real keys: a checkpoint of the full network (point and track
  heads included, as released) loads into the network the adapter builds (camera and depth
  heads only), and a missing key is refused;
- the decoding against upstream's own ``pose_encoding_to_extri_intri`` on the real network's
  pose encoding, and depth / confidence as the real depth head gives them;
- ``merg3r infer-subset --backend vggt`` end to end: the prediction contract, the weights hash,
  one model load for all subsets.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
vggt_module = pytest.importorskip(
    "vggt.models.vggt", reason="the official VGGT package (facebookresearch/vggt) is not installed"
)
safetensors_torch = pytest.importorskip("safetensors.torch")

from merg3r_flow.backends import convert, registry, vggt  # noqa: E402
from merg3r_flow.backends import neural_common as nc  # noqa: E402
from merg3r_flow.errors import InputError  # noqa: E402
from tests.backends.tiny import infer_subset_with, tiny_subset  # noqa: E402

IMAGE_SIZE = 70  # input width 70 ('crop'): a 5 x 4 patch grid for 64 x 48 images


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random-weight checkpoint of the whole VGGT (all four heads), as released."""
    torch.manual_seed(0)
    full = vggt_module.VGGT()
    path = tmp_path_factory.mktemp("vggt") / "model.safetensors"
    safetensors_torch.save_file({k: v.contiguous() for k, v in full.state_dict().items()}, path)
    return path


def test_the_released_layout_loads_and_a_missing_key_is_refused(checkpoint: Path) -> None:
    state = nc.load_state_dict(checkpoint, "vggt")
    backend = vggt.Backend(vggt.Options(weights=checkpoint))
    model = backend.build_model()
    assert model.point_head is None and model.track_head is None
    assert backend.unexpected_weight_modules == vggt.VGGT_UNUSED_HEADS
    built = set(model.state_dict())
    assert built < set(state)
    assert {k.split(".")[0] for k in set(state) - built} == set(vggt.VGGT_UNUSED_HEADS)
    nc.apply_state_dict(model, state, checkpoint, "vggt", vggt.VGGT_UNUSED_HEADS)
    state.pop(next(iter(sorted(built))))
    with pytest.raises(InputError, match="1 missing keys"):
        nc.apply_state_dict(model, state, checkpoint, "vggt", vggt.VGGT_UNUSED_HEADS)


def test_real_outputs_decode_as_upstream_decodes_them(tmp_path: Path) -> None:
    from scipy.spatial.transform import Rotation
    from vggt.utils.pose_enc import pose_encoding_to_extri_intri

    torch.manual_seed(1)
    net = vggt.Backend(vggt.Options()).build_model().eval()
    subset = tiny_subset(tmp_path, 3)
    seen: dict[str, np.ndarray] = {}
    rot = Rotation.from_euler("xyz", [[0.1 * i, -0.05 * i, 0.02 * i] for i in range(3)])
    known = np.concatenate(  # t, quaternion xyzw, fov_h, fov_w of a valid camera per frame
        [np.array([[0.2 * i, 0.0, 0.1] for i in range(3)]), rot.as_quat(),
         np.full((3, 1), 0.9), np.full((3, 1), 1.1)], axis=1,
    )  # fmt: skip

    class Recorder(torch.nn.Module):
        """The real network's outputs; the random pose encoding is recorded, then replaced by
        ``known`` (random weights predict no valid camera) so that every frame registers."""

        def forward(self, imgs: torch.Tensor) -> dict[str, torch.Tensor]:
            out = net(imgs)
            seen.update({k: v.float().numpy() for k, v in out.items() if torch.is_tensor(v)})
            seen["hw"] = np.array(imgs.shape[-2:])
            out["pose_enc"] = torch.tensor(known[None], dtype=torch.float32)
            return out

    options = vggt.Options(image_size=IMAGE_SIZE)
    pred = vggt.Backend(options, model=Recorder()).predict(subset, device="cpu")
    pred.validate(3)
    H, W = (int(v) for v in seen["hw"])
    assert pred.depth.shape == (3, H, W) and seen["depth"].shape == (1, 3, H, W, 1)
    assert set(seen) >= {"pose_enc", "depth", "depth_conf"} and "world_points" not in seen
    # our decoding of the real (random) encoding equals upstream's
    ext, intr = pose_encoding_to_extri_intri(torch.tensor(seen["pose_enc"]), (H, W))
    ours_P, ours_K = convert.vggt_pose_encoding_to_cameras(seen["pose_enc"][0], (H, W))
    np.testing.assert_allclose(ours_P, ext[0].numpy(), atol=1e-5)
    np.testing.assert_allclose(ours_K, intr[0].numpy(), rtol=1e-4, atol=1e-4)
    # the known encoding: every frame registered, depth and confidence the depth head's
    assert pred.registered.all()
    known_P, _ = convert.vggt_pose_encoding_to_cameras(known, (H, W))
    np.testing.assert_allclose(pred.cam_from_world, known_P, atol=1e-6)
    for i in range(3):
        keep = pred.confidence[i] > 0
        assert keep.mean() > 0.5
        np.testing.assert_allclose(pred.depth[i][keep], seen["depth"][0, i, ..., 0][keep],
                                   rtol=1e-5)  # fmt: skip
        np.testing.assert_allclose(pred.confidence[i][keep],
                                   seen["depth_conf"][0, i][keep] - 1.0, rtol=1e-4)  # fmt: skip


def test_infer_subset_runs_the_real_network_end_to_end(
    tiny_partitioned: Path, checkpoint: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(registry, "_SHARED", {})  # the model is dropped after the test
    options = {"image_size": IMAGE_SIZE}
    for group, attrs in infer_subset_with(tiny_partitioned, tmp_path, "vggt", options, checkpoint):
        assert attrs.model == "vggt" and attrs.version == "0.0.1"
        h, w_px = group["depth"].shape[1:]
        assert w_px == IMAGE_SIZE and h % 14 == 0
