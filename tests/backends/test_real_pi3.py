"""The ``pi3`` backend through the real upstream network (random weights), where the official
package is installed; skipped otherwise (as in CI: it is not on PyPI).

Exercised upstream: yyfz/Pi3 at commit 9fa3ddb3f8d53041f8b2738df404f62223bbaa7b (2026-05-18),
installed from a local checkout with ``pip install --no-deps ./Pi3``. The official VGGT sources
(facebookresearch/vggt) could not be brought onto the development machine (the repository
snapshot is larger than the fetch limit), so the ``vggt`` adapter is tested only against
modules that follow its conventions (``test_neural_backends.py``).

What the tests check, with Pi3X (the default variant) built at its one size (about 1.0 B
parameters without its multimodal branch, 1.36 B with it) and run on a few frames at a small
``pixel_limit`` on the CPU:
- the weights rule against the real keys: a checkpoint saved from the full Pi3X (the released
  checkpoint holds the multimodal branch) loads into the network the adapter builds
  (``use_multimodal=False``), and a checkpoint with a missing key is refused;
- the conversion of the real outputs: ``cam_from_world`` is the inverse of ``camera_poses``,
  depth is the z of ``local_points`` and confidence ``sigmoid(conf)``;
- ``merg3r infer-subset --backend pi3`` end to end: the prediction contract (shapes, dtypes),
  the weights hash and path, one model load for all subsets.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pi3x_module = pytest.importorskip(
    "pi3.models.pi3x", reason="the official Pi3 package (yyfz/Pi3) is not installed"
)
safetensors_torch = pytest.importorskip("safetensors.torch")

from merg3r_flow.backends import convert, pi3, registry  # noqa: E402
from merg3r_flow.errors import InputError  # noqa: E402
from tests.backends.tiny import infer_subset_with, tiny_subset  # noqa: E402

PIXEL_LIMIT = 14 * 14 * 24  # a 6 x 4 patch grid for 64 x 48 images: a fast CPU forward pass
FOCAL = 70.0  # pixels of the model input


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random-weight checkpoint of the full Pi3X (multimodal branch included), as released."""
    torch.manual_seed(0)
    full = pi3x_module.Pi3X(use_multimodal=True)
    path = tmp_path_factory.mktemp("pi3x") / "model.safetensors"
    safetensors_torch.save_file({k: v.contiguous() for k, v in full.state_dict().items()}, path)
    return path


def test_the_released_layout_loads_and_a_missing_key_is_refused(
    checkpoint: Path, tmp_path: Path
) -> None:
    from merg3r_flow.backends import neural_common as nc

    state = nc.load_state_dict(checkpoint, "pi3")
    backend = pi3.Backend(pi3.Options(weights=checkpoint))
    model = backend.build_model()
    built = set(model.state_dict())
    assert built < set(state)  # the multimodal branch is in the file, not in the network
    assert {k.split(".")[0] for k in set(state) - built} == set(pi3.PI3X_MULTIMODAL)
    nc.apply_state_dict(model, state, checkpoint, "pi3", pi3.PI3X_MULTIMODAL)
    state.pop(next(iter(sorted(built))))
    with pytest.raises(InputError, match="1 missing keys"):
        nc.apply_state_dict(model, state, checkpoint, "pi3", pi3.PI3X_MULTIMODAL)


def test_real_outputs_are_converted_by_the_conventions(tmp_path: Path) -> None:
    torch.manual_seed(1)
    net = pi3x_module.Pi3X(use_multimodal=False).eval()
    subset = tiny_subset(tmp_path, 3)
    seen: dict[str, np.ndarray] = {}

    class Recorder(torch.nn.Module):
        """The real network's outputs, with ``local_points`` x, y replaced by the pinhole
        back-projection of its z at a known focal length (random weights predict no
        consistent intrinsics): the known answer of the intrinsics fit."""

        def forward(self, imgs: torch.Tensor) -> dict[str, torch.Tensor]:
            out = net(imgs)
            _, _, _, hh, ww = imgs.shape
            v, u = torch.meshgrid(torch.arange(hh), torch.arange(ww), indexing="ij")
            z = out["local_points"][..., 2]
            x = (u - (ww - 1) / 2) / FOCAL * z
            y = (v - (hh - 1) / 2) / FOCAL * z
            out["local_points"] = torch.stack([x, y, z], -1)
            seen.update({k: v.float().numpy() for k, v in out.items() if torch.is_tensor(v)})
            return out

    backend = pi3.Backend(pi3.Options(pixel_limit=PIXEL_LIMIT), model=Recorder())
    pred = backend.predict(subset, device="cpu")
    pred.validate(3)
    w, h = convert.pi3_target_size(64, 48, PIXEL_LIMIT)
    assert pred.depth.shape == (3, h, w) and seen["local_points"].shape == (1, 3, h, w, 3)
    reg = pred.registered.astype(bool)
    assert reg.all()
    c2w = seen["camera_poses"][0].astype(np.float64)
    for i in np.flatnonzero(reg):
        cam_from_world = np.linalg.inv(c2w[i])[:3]
        np.testing.assert_allclose(pred.cam_from_world[i], cam_from_world, atol=1e-4)
        keep = pred.confidence[i] > 0
        np.testing.assert_allclose(
            pred.depth[i][keep], seen["local_points"][0, i, ..., 2][keep], rtol=1e-5
        )
        sigmoid = 1.0 / (1.0 + np.exp(-seen["conf"][0, i, ..., 0].astype(np.float64)))
        np.testing.assert_allclose(pred.confidence[i][keep], sigmoid[keep], rtol=1e-4)
        np.testing.assert_allclose(
            pred.K[i], [[FOCAL, 0, (w - 1) / 2], [0, FOCAL, (h - 1) / 2], [0, 0, 1]], rtol=1e-3
        )


def test_infer_subset_runs_the_real_network_end_to_end(
    tiny_partitioned: Path, checkpoint: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(registry, "_SHARED", {})  # the model is dropped after the test
    options = {"pixel_limit": PIXEL_LIMIT}
    w_px, h_px = convert.pi3_target_size(64, 48, PIXEL_LIMIT)
    for group, attrs in infer_subset_with(tiny_partitioned, tmp_path, "pi3", options, checkpoint):
        assert attrs.model == "pi3:pi3x" and attrs.version == "0.1"
        assert group["depth"].shape[1:] == (h_px, w_px)


def test_the_gpu_check_runs_at_tiny_size_on_the_cpu(tmp_path: Path) -> None:
    """``benchmarks/gpu_check.py`` end to end on the CPU: two sizes through infer-subset, then
    the probe for the largest T (stopped here by ``--probe-max``), one JSON with every row."""
    import json

    from benchmarks import gpu_check

    out = tmp_path / "gpu_check.json"
    code = gpu_check.main([
        "--backends", "pi3", "vggt", "--device", "cpu", "--sizes", "2", "3",
        "--pixel-limit", str(PIXEL_LIMIT), "--width", "64", "--height", "48",
        "--probe", "--probe-max", "5", "--budget-s", "600",
        "--work", str(tmp_path / "work"), "--out", str(out),
    ])  # fmt: skip
    assert code == 0
    result = json.loads(out.read_text())
    pi3_entry = result["backends"]["pi3"]
    assert [r["T"] for r in pi3_entry["rows"]] == [2, 3]
    assert all(r["ok"] and r["frames"] == r["T"] and r["peak_mib"] > 0 for r in pi3_entry["rows"])
    assert pi3_entry["parameters"] > 9e8 and pi3_entry["build_and_load_s"] > 0
    assert [p["T"] for p in pi3_entry["probe"]] == [4, 5]
    assert all(p["fits"] for p in pi3_entry["probe"])
    assert pi3_entry["largest_T_that_fits"] == 5
    if "skipped" in result["backends"]["vggt"]:
        assert "vggt" in result["backends"]["vggt"]["skipped"]
    assert result["machine"]["device"] == "cpu" and result["wall_s"] > 0
