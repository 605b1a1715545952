"""The ``simulated`` geometry backend: ground truth of a synthetic scene with realistic errors.

For benchmarks and tests only. It reads the exact cameras and z-depth of a dataset written by
``merg3r synth`` and returns them in a random per-subset Sim(3) gauge, with configurable
errors (all drawn from generators seeded by ``(seed, subset_id, image_id)``, so a prediction
is deterministic and an image seen by two subsets gets independent errors):

- pose noise: the rotation is ``exp([w]_x) R_true`` with ``w ~ N(0, (sigma_r^2 / 3) I)``
  (RMS angle ``rotation_noise_deg``); the camera centre moves by ``d ~ N(0, (sigma_t^2 / 3) I)``
  with ``sigma_t = translation_noise * scene_scale`` (RMS distance ``sigma_t``);
- focal error: ``fx`` and ``fy`` are multiplied by ``exp(e)``, ``e ~ N(0, focal_error^2)``;
- depth: ``depth_pred = s * depth_true * exp(l + p)`` with ``l`` a smooth field (bilinear over
  a coarse grid of Gaussian nodes, scaled so its RMS over the frame's valid pixels is
  ``depth_noise_lowfreq``) and ``p ~ N(0, depth_noise_pixel^2)`` per pixel;
- outliers: with probability ``outlier_rate`` a frame gets a uniformly random rotation and a
  centre moved by 0.5 to 2 scene scales in a random direction;
- a fold: in the subsets listed in ``fold_subsets``, the last ``fold_fraction`` of the frames
  (in subset order) are turned together by ``fold_deg`` about the world's vertical axis (z)
  through the point the subset's cameras look at (the mean over its frames of the camera centre
  plus the median depth along the optical axis), their depth unchanged: what classical SfM
  does to a stretch of views on a symmetric object, a wrong part that is consistent in itself;
- confidence: ``exp(-|r| / confidence_sigma) * frame_factor`` per pixel, ``r = exp(l + p) - 1``
  the injected relative depth error, ``frame_factor = max(confidence_floor,
  exp(-angle_deg / confidence_rotation_deg - centre_error / (scene_scale *
  confidence_translation)))`` from the frame's injected pose error; 0 where there is no depth.

The noisy truth is then moved into the subset's gauge ``subset_from_world = (s, R, t)``
(uniform random rotation, log-uniform scale, Gaussian translation), recorded in
``SubsetPrediction.info`` so tests and benchmarks can undo it (:func:`gauge_from_info`).

``scene_scale`` is the median distance of all ground-truth camera centres to their
coordinate-wise median (the median positive true depth of the subset when the cameras do not
move). Prediction resolution: original size divided by the smallest integer factor ``f`` with
``max(W, H) / f <= depth_max_side``; depth is the area average of inverse depth over each
``f x f`` block (exact for planes at the block centre; 0 when any pixel of the block has no
depth), and ``pred_from_orig = resize_crop_affine(1/f, 1/f)`` exactly (the right/bottom
remainder is dropped; frames smaller than the subset's largest are zero-padded right/bottom).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from merg3r_flow.backends.base import SubsetInput, SubsetPrediction, affine3, resize_crop_affine
from merg3r_flow.errors import InputError
from merg3r_flow.geometry.cameras import CameraSet
from merg3r_flow.geometry.rotations import rotation_about_axis, so3_exp
from merg3r_flow.geometry.sim3 import Sim3, sim3_from_matrix, sim3_to_matrix, transform_poses

NAME = "simulated"
#: version of the noise model; bump when the same options would give different predictions.
VERSION = "1"


class Options(BaseModel):
    """Options of the ``simulated`` backend (see the module docstring for the noise model)."""

    model_config = ConfigDict(extra="forbid")

    reference: Path | None = Field(
        None,
        description="root of the synthetic dataset holding gt/ (scene.json, COLMAP model, "
        "depth.zarr); None looks in the images folder and its parent",
    )
    seed: int = Field(0, ge=0, description="random seed of every injected error and the gauge")
    rotation_noise_deg: float = Field(
        1.0, ge=0.0, le=180.0, description="RMS rotation error per frame, degrees"
    )
    translation_noise: float = Field(
        0.01, ge=0.0, description="RMS camera-centre error per frame, in scene scales"
    )
    focal_error: float = Field(
        0.02, ge=0.0, le=1.0, description="std of the log focal-length error per frame"
    )
    depth_noise_lowfreq: float = Field(
        0.02,
        ge=0.0,
        le=1.0,
        description="RMS of the smooth multiplicative (log) depth error field per frame",
    )
    depth_noise_cells: int = Field(
        3, ge=1, le=64, description="grid cells per image side of the smooth depth error field"
    )
    depth_noise_pixel: float = Field(
        0.01, ge=0.0, le=1.0, description="std of the per-pixel multiplicative (log) depth error"
    )
    outlier_rate: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="probability that a frame is catastrophically wrong (random pose)",
    )
    unregistered_rate: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="probability that an image is not registered, in every subset holding it "
        "(as a classical backend loses views; drawn per image id)",
    )
    fold_subsets: list[int] = Field(
        default_factory=list, description="subset ids whose last frames are folded (see module)"
    )
    fold_fraction: float = Field(
        0.3, gt=0.0, le=1.0, description="fraction of a folded subset's frames that are turned"
    )
    fold_deg: float = Field(
        180.0, ge=-360.0, le=360.0, description="angle of the fold about the vertical, degrees"
    )
    depth_max_side: int = Field(
        518, ge=8, description="longest side of the prediction (depth) image, pixels"
    )
    confidence_sigma: float = Field(
        0.05, gt=0.0, description="relative depth error at which pixel confidence drops by 1/e"
    )
    confidence_rotation_deg: float = Field(
        5.0, gt=0.0, description="rotation error (degrees) at which frame confidence drops by 1/e"
    )
    confidence_translation: float = Field(
        0.05,
        gt=0.0,
        description="centre error (scene scales) at which frame confidence drops by 1/e",
    )
    confidence_floor: float = Field(
        1e-3, ge=0.0, le=1.0, description="smallest per-frame confidence factor"
    )
    random_gauge: bool = Field(
        True, description="move each subset into a random Sim(3) frame (False: the true frame)"
    )
    gauge_scale_min: float = Field(0.2, gt=0.0, description="smallest gauge scale")
    gauge_scale_max: float = Field(5.0, gt=0.0, description="largest gauge scale (log-uniform)")
    gauge_translation: float = Field(
        2.0, ge=0.0, description="std of the gauge translation per axis, in gauge scene scales"
    )

    @model_validator(mode="after")
    def _scale_range(self) -> Options:
        if self.gauge_scale_min > self.gauge_scale_max:
            raise ValueError("gauge_scale_min must not exceed gauge_scale_max")
        return self


# --------------------------------------------------------------------------------------------
# pure helpers


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """[3, 3] rotation drawn uniformly on SO(3) (normalised Gaussian quaternion)."""
    q = rng.standard_normal(4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def downsample_factor(width: int, height: int, max_side: int) -> int:
    """Smallest integer ``f >= 1`` with ``max(width, height) / f <= max_side``."""
    return max(1, math.ceil(max(width, height) / max_side))


def downsample_depth(depth: np.ndarray, factor: int) -> np.ndarray:
    """Area-average inverse depth over ``factor x factor`` blocks.

    Args:
        depth: [H, W] z-depth, 0 where there is none.
        factor: block side ``f``; the output pixel (u, v) is centred on original pixel
            ``(f u + (f - 1) / 2, f v + (f - 1) / 2)`` (OpenCV centres), i.e. its
            ``pred_from_orig`` is ``resize_crop_affine(1 / f, 1 / f)``.

    Returns:
        [H // f, W // f] float32 depth: ``1 / mean(1 / d)`` over the block (exact for a plane
        seen by a pinhole camera), 0 where any pixel of the block has no depth.
    """
    depth = np.asarray(depth, np.float32)
    if factor == 1:
        return depth.copy()
    h, w = depth.shape[0] // factor, depth.shape[1] // factor
    block = depth[: h * factor, : w * factor].astype(np.float64)
    block = block.reshape(h, factor, w, factor)
    valid = np.all(block > 0, axis=(1, 3))
    inv = np.where(block > 0, 1.0 / np.where(block > 0, block, 1.0), 0.0).mean(axis=(1, 3))
    return np.where(valid, 1.0 / np.where(valid, inv, 1.0), 0.0).astype(np.float32)


def _interp_weights(n: int, cells: int) -> np.ndarray:
    """[n, cells + 1] bilinear weights of n pixel centres spread over ``cells`` grid cells."""
    pos = np.linspace(0.0, cells, n) if n > 1 else np.zeros(1)
    lo = np.minimum(np.floor(pos).astype(np.int64), cells - 1)
    frac = pos - lo
    W = np.zeros((n, cells + 1))
    W[np.arange(n), lo] = 1.0 - frac
    W[np.arange(n), lo + 1] = frac
    return W


def smooth_field(nodes: np.ndarray, height: int, width: int) -> np.ndarray:
    """[height, width] bilinear interpolation of grid ``nodes`` [c + 1, c + 1] over the image
    (the node grid's corners sit on the corner pixel centres)."""
    cells = nodes.shape[0] - 1
    return _interp_weights(height, cells) @ nodes @ _interp_weights(width, cells).T


def scene_scale_of(cameras: CameraSet) -> float:
    """Median distance of the camera centres to their coordinate-wise median (0 if < 2)."""
    if len(cameras) < 2:
        return 0.0
    centres = cameras.centers()
    return float(np.median(np.linalg.norm(centres - np.median(centres, axis=0), axis=1)))


def gauge_from_info(info: dict[str, float | int | str]) -> Sim3:
    """The ``subset_from_world`` Sim(3) recorded by this backend in ``SubsetPrediction.info``."""
    return sim3_from_matrix(np.array(json.loads(str(info["subset_from_world"])), np.float64))


def _seed_int(value: int) -> int:
    return int(value) % (1 << 64)


# --------------------------------------------------------------------------------------------
# ground truth


@dataclass(frozen=True)
class GroundTruth:
    """What the backend keeps of a synthetic dataset: cameras and where each depth map is.

    Attributes:
        root: dataset root (holds ``gt/``).
        cameras: true cameras (world frame, metres).
        distractors: names of frames that belong to no scene (never registered).
        depth_rows: image name -> row of ``gt/depth.zarr/depth``.
        depth_shape: (H, W) of the depth maps.
        scene_scale: see the module docstring (0 when the cameras do not move).
    """

    root: Path
    cameras: CameraSet
    distractors: frozenset[str]
    depth_rows: dict[str, int]
    depth_shape: tuple[int, int]
    scene_scale: float


def _refuse(folder: Path, why: str) -> InputError:
    return InputError(
        f"{folder}: {why}; the simulated backend needs a synthetic dataset made with "
        "`merg3r synth` (gt/scene.json, gt/depth.zarr, COLMAP gt/)"
    )


def find_ground_truth(dataset_root: Path, reference: Path | None = None) -> Path:
    """The synthetic dataset root: ``reference`` when given, else ``dataset_root`` or its
    parent, whichever holds ``gt/scene.json`` and ``gt/depth.zarr``.

    Raises:
        InputError: no ground truth there (names the folder and the fix).
    """
    candidates = [Path(reference)] if reference is not None else [dataset_root, dataset_root.parent]
    for root in candidates:
        if (root / "gt" / "scene.json").is_file() and (root / "gt" / "depth.zarr").is_dir():
            return root
    if reference is not None:
        raise _refuse(Path(reference), "no ground truth (gt/scene.json, gt/depth.zarr) there")
    raise _refuse(
        dataset_root, "no ground truth (gt/scene.json, gt/depth.zarr) here or in its parent"
    )


def load_ground_truth(root: Path) -> GroundTruth:
    """Read the cameras, distractor names and depth index of the synthetic dataset ``root``."""
    import zarr

    from merg3r_flow.io.reference import load_reference

    ref = load_reference(root)
    try:
        group = zarr.open_group(str(root / "gt" / "depth.zarr"), mode="r")
        names = [str(n) for n in group.attrs["image_names"]]
        array = group["depth"]
        shape = tuple(int(s) for s in array.shape)
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise _refuse(root / "gt" / "depth.zarr", f"unreadable depth maps ({exc})") from exc
    if len(shape) != 3 or shape[0] != len(names):
        raise _refuse(root / "gt" / "depth.zarr", f"depth has shape {shape} for {len(names)} names")
    scale = scene_scale_of(ref.cameras)
    return GroundTruth(
        root=root,
        cameras=ref.cameras,
        distractors=frozenset(ref.distractors),
        depth_rows={n: i for i, n in enumerate(names)},
        depth_shape=(shape[1], shape[2]),
        scene_scale=scale,
    )


def _gt_name(subset: SubsetInput, name: str, root: Path) -> str:
    """The ground-truth name (relative to ``root/images``) of catalogue name ``name``."""
    try:
        return (subset.dataset_root / name).relative_to(root / "images").as_posix()
    except ValueError:
        return name


# --------------------------------------------------------------------------------------------
# noise model


@dataclass(frozen=True)
class _FrameDraws:
    """Every random number of one frame, drawn in a fixed order (depth noise comes last)."""

    outlier_u: float
    rot: np.ndarray  # [3] standard normal
    centre: np.ndarray  # [3] standard normal
    focal: float  # standard normal
    outlier_rotation: np.ndarray  # [3, 3]
    outlier_dir: np.ndarray  # [3] standard normal
    outlier_dist: float  # uniform [0.5, 2]
    nodes: np.ndarray  # [c + 1, c + 1] standard normal


def _draw_frame(rng: np.random.Generator, cells: int) -> _FrameDraws:
    return _FrameDraws(
        outlier_u=float(rng.random()),
        rot=rng.standard_normal(3),
        centre=rng.standard_normal(3),
        focal=float(rng.standard_normal()),
        outlier_rotation=random_rotation(rng),
        outlier_dir=rng.standard_normal(3),
        outlier_dist=float(rng.uniform(0.5, 2.0)),
        nodes=rng.standard_normal((cells + 1, cells + 1)),
    )


def sample_gauge(rng: np.random.Generator, scene_scale: float, options: Options) -> Sim3:
    """A random ``subset_from_world``: uniform rotation, log-uniform scale in
    [gauge_scale_min, gauge_scale_max], translation ``N(0, (gauge_translation * s *
    scene_scale)^2)`` per axis."""
    R = random_rotation(rng)
    lo, hi = math.log(options.gauge_scale_min), math.log(options.gauge_scale_max)
    s = float(math.exp(rng.uniform(lo, hi)))
    t = rng.standard_normal(3) * options.gauge_translation * s * max(scene_scale, 1e-12)
    return s, R, t


def _noisy_pose(
    cam_from_world: np.ndarray, draws: _FrameDraws, scene_scale: float, options: Options
) -> tuple[np.ndarray, float, float, bool]:
    """Perturbed [3, 4] pose, injected rotation error (deg), centre error (world units) and
    whether the frame is an outlier."""
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    C = -R.T @ t
    outlier = draws.outlier_u < options.outlier_rate
    if outlier:
        R_new = draws.outlier_rotation
        direction = draws.outlier_dir / max(np.linalg.norm(draws.outlier_dir), 1e-12)
        C_new = C + direction * draws.outlier_dist * scene_scale
    else:
        sigma_r = math.radians(options.rotation_noise_deg) / math.sqrt(3.0)
        R_new = so3_exp(draws.rot * sigma_r) @ R
        C_new = C + draws.centre * (options.translation_noise * scene_scale / math.sqrt(3.0))
    cos = np.clip((np.trace(R_new @ R.T) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.degrees(math.acos(float(cos)))
    pose = np.concatenate([R_new, (-R_new @ C_new)[:, None]], axis=1)
    return pose, angle, float(np.linalg.norm(C_new - C)), outlier


def frame_confidence_factor(
    angle_deg: float, centre_error: float, scene_scale: float, options: Options
) -> float:
    """``max(floor, exp(-angle / confidence_rotation_deg - centre_error / (scene_scale *
    confidence_translation)))``: lower for frames with larger injected pose error."""
    rel = centre_error / max(scene_scale, 1e-12)
    value = math.exp(
        -angle_deg / options.confidence_rotation_deg - rel / options.confidence_translation
    )
    return max(options.confidence_floor, value)


def noisy_depth(
    depth: np.ndarray,
    nodes: np.ndarray,
    rng: np.random.Generator,
    options: Options,
) -> tuple[np.ndarray, np.ndarray]:
    """Multiplicative depth noise and its per-pixel confidence (before the frame factor).

    Args:
        depth: [h, w] float32 true z-depth (0 = none).
        nodes: [c + 1, c + 1] standard-normal nodes of the smooth field.
        rng: the frame's generator, for the per-pixel noise.
        options: noise levels.

    Returns:
        ``(depth * exp(l + p), exp(-|exp(l + p) - 1| / confidence_sigma))``, both [h, w]
        float32 and 0 where ``depth`` is 0.
    """
    valid = depth > 0
    log_err = np.zeros(depth.shape, np.float64)
    if options.depth_noise_lowfreq > 0 and np.any(valid):
        field = smooth_field(nodes, *depth.shape)
        rms = float(np.sqrt(np.mean(field[valid] ** 2)))
        if rms > 0:
            log_err += field * (options.depth_noise_lowfreq / rms)
    if options.depth_noise_pixel > 0:
        log_err += rng.standard_normal(depth.shape) * options.depth_noise_pixel
    factor = np.exp(log_err)
    out = np.where(valid, depth * factor, 0.0).astype(np.float32)
    conf = np.where(valid, np.exp(-np.abs(factor - 1.0) / options.confidence_sigma), 0.0)
    return out, conf.astype(np.float32)


# --------------------------------------------------------------------------------------------
# the backend


#: the last ground truth read, by (resolved root, scene.json mtime in ns); see Backend.
_GT_CACHE: dict[tuple[str, int], GroundTruth] = {}


class Backend:
    """Ground truth of a synthetic dataset, in a random per-subset gauge, with errors."""

    name = NAME

    def __init__(self, options: Options) -> None:
        self.options = options

    def ground_truth(self, subset: SubsetInput) -> GroundTruth:
        """The ground truth of ``subset``'s dataset; InputError when there is none.

        The last dataset read is kept for the process (keyed by its resolved root and the
        modification time of ``gt/scene.json``), so the cameras of a 10,000-image dataset are
        parsed once per worker, not once per subset.
        """
        root = find_ground_truth(Path(subset.dataset_root), self.options.reference)
        key = (str(root.resolve()), (root / "gt" / "scene.json").stat().st_mtime_ns)
        cached = _GT_CACHE.get(key)
        if cached is None:
            cached = load_ground_truth(root)
            _GT_CACHE.clear()
            _GT_CACHE[key] = cached
        return cached

    def _fold(
        self,
        gt: GroundTruth,
        rows: list[int | None],
        true_depth: dict[str, np.ndarray],
        gt_names: list[str],
    ) -> Sim3:
        """The fold ``x -> R (x - c) + c`` (world frame): ``fold_deg`` about the vertical
        through the point ``c`` the subset's cameras look at (module docstring)."""
        from merg3r_flow.align.views import camera_centers

        seen = [
            (row, true_depth[name])
            for row, name in zip(rows, gt_names, strict=True)
            if row is not None  # a distractor has no ground truth
        ]
        c = np.zeros(3)
        if seen:
            poses = gt.cameras.cam_from_world[[row for row, _d in seen]]
            depth = np.array([np.median(d[d > 0]) if np.any(d > 0) else 1.0 for _r, d in seen])
            c = np.mean(camera_centers(poses) + depth[:, None] * poses[:, 2, :3], axis=0)
        R = rotation_about_axis(np.array([0.0, 0.0, 1.0]), math.radians(self.options.fold_deg))
        return 1.0, R, c - R @ c

    def predict(self, subset: SubsetInput, device: str | None = None) -> SubsetPrediction:
        """Predict one subset (``device`` is ignored: numpy on the CPU).

        Raises:
            InputError: no ground truth, an image unknown to it, or an image whose size
                differs from its true camera's.
        """
        opts = self.options
        gt = self.ground_truth(subset)
        T = len(subset)
        ids = [int(i) for i in np.asarray(subset.image_ids).reshape(-1)]
        sizes = np.asarray(subset.sizes, np.int64).reshape(T, 2)
        cam_index = gt.cameras.index()

        gt_names = [_gt_name(subset, n, gt.root) for n in subset.names]
        rows: list[int | None] = []
        for name, key in zip(subset.names, gt_names, strict=True):
            if key in cam_index:
                if key not in gt.depth_rows:
                    raise _refuse(gt.root / "gt" / "depth.zarr", f"no depth map for {key!r}")
                rows.append(cam_index[key])
            elif key in gt.distractors:
                rows.append(None)
            else:
                raise InputError(
                    f"{gt.root}: image {name!r} is not in its ground truth; the simulated "
                    "backend only runs on the synthetic dataset it was generated from"
                )

        factors = [downsample_factor(int(w), int(h), opts.depth_max_side) for w, h in sizes]
        h = max(int(s[1]) // f for s, f in zip(sizes, factors, strict=True)) if T else 0
        w = max(int(s[0]) // f for s, f in zip(sizes, factors, strict=True)) if T else 0

        scale = gt.scene_scale
        true_depth = self._load_depths(gt, gt_names, rows)
        if scale <= 0:
            positive = [d[d > 0] for d in true_depth.values() if np.any(d > 0)]
            scale = float(np.median(np.concatenate(positive))) if positive else 1.0

        gauge_rng = np.random.default_rng(
            np.random.SeedSequence(
                [opts.seed, _seed_int(subset.subset_id), 7, *map(_seed_int, ids)]
            )
        )
        gauge = (
            sample_gauge(gauge_rng, scale, opts)
            if opts.random_gauge
            else (1.0, np.eye(3), np.zeros(3))
        )

        cam_from_world = np.full((T, 3, 4), np.nan)
        K = np.full((T, 3, 3), np.nan)
        pred_from_orig = np.zeros((T, 2, 3))
        depth = np.zeros((T, h, w), np.float32)
        confidence = np.zeros((T, h, w), np.float32)
        registered = np.zeros(T, bool)
        outliers: list[int] = []
        fold = (
            self._fold(gt, rows, true_depth, gt_names)
            if subset.subset_id in opts.fold_subsets
            else None
        )
        folded: list[int] = []

        for i in range(T):
            f = factors[i]
            pred_from_orig[i] = resize_crop_affine(1.0 / f, 1.0 / f)
            row = rows[i]
            if row is None:
                continue
            lost = np.random.default_rng(np.random.SeedSequence([opts.seed, 13, _seed_int(ids[i])]))
            if opts.unregistered_rate > 0 and lost.random() < opts.unregistered_rate:
                continue
            W0, H0 = int(gt.cameras.width[row]), int(gt.cameras.height[row])
            if (int(sizes[i, 0]), int(sizes[i, 1])) != (W0, H0):
                raise InputError(
                    f"{subset.paths[i]}: image is {sizes[i, 0]}x{sizes[i, 1]} but its ground "
                    f"truth is {W0}x{H0}; regenerate the dataset with merg3r synth"
                )
            if true_depth[gt_names[i]].shape != (H0, W0):
                raise _refuse(
                    gt.root / "gt" / "depth.zarr",
                    f"depth of {gt_names[i]!r} is not {H0}x{W0} like its camera",
                )
            rng = np.random.default_rng(
                np.random.SeedSequence(
                    [opts.seed, _seed_int(subset.subset_id), 11, _seed_int(ids[i])]
                )
            )
            draws = _draw_frame(rng, opts.depth_noise_cells)
            pose, angle, centre_err, outlier = _noisy_pose(
                gt.cameras.cam_from_world[row], draws, scale, opts
            )
            if outlier:
                outliers.append(ids[i])
            if fold is not None and i >= T - math.ceil(opts.fold_fraction * T):
                pose = transform_poses(pose[None], fold)[0]
                folded.append(ids[i])
            cam_from_world[i] = transform_poses(pose[None], gauge)[0]
            Ki = affine3(pred_from_orig[i]) @ gt.cameras.K[row]
            focal = math.exp(draws.focal * opts.focal_error)
            Ki[0, 0] *= focal
            Ki[1, 1] *= focal
            K[i] = Ki
            d_small = downsample_depth(true_depth[gt_names[i]], f)
            d_noisy, c_pix = noisy_depth(d_small, draws.nodes, rng, opts)
            hi, wi = d_small.shape
            depth[i, :hi, :wi] = d_noisy * np.float32(gauge[0])
            frame = frame_confidence_factor(angle, centre_err, scale, opts)
            confidence[i, :hi, :wi] = c_pix * np.float32(frame)
            registered[i] = True

        info: dict[str, float | int | str] = {
            "ground_truth": str(gt.root),
            "subset_from_world": json.dumps(sim3_to_matrix(gauge).tolist()),
            "gauge_scale": float(gauge[0]),
            "scene_scale": float(scale),
            "registered": int(registered.sum()),
            "outliers": len(outliers),
            "outlier_image_ids": json.dumps(outliers),
            "folded_image_ids": json.dumps(folded),
        }
        return SubsetPrediction(
            cam_from_world=cam_from_world,
            K=K,
            pred_from_orig=pred_from_orig,
            depth=depth,
            confidence=confidence,
            registered=registered,
            model=NAME,
            version=VERSION,
            info=info,
        )

    @staticmethod
    def _load_depths(
        gt: GroundTruth, gt_names: list[str], rows: list[int | None]
    ) -> dict[str, np.ndarray]:
        """True [H, W] depth of the subset's registered frames only (one zarr chunk each)."""
        import zarr

        array = zarr.open_group(str(gt.root / "gt" / "depth.zarr"), mode="r")["depth"]
        out: dict[str, np.ndarray] = {}
        for name, row in zip(gt_names, rows, strict=True):
            if row is not None and name not in out:
                # frames of an internet collection sit top-left in a grid of the largest size
                h, w = int(gt.cameras.height[row]), int(gt.cameras.width[row])
                out[name] = np.asarray(array[gt.depth_rows[name]], np.float32)[:h, :w]
        return out
