"""The ``colmap`` backend: classical local structure-from-motion of one subset with pycolmap.

Runs offline on a CPU with no weights (the default backend and what the demo uses). Steps, in
a temporary folder removed afterwards (inside ``SubsetInput.scratch_dir``: the workspace, where
a rerun sweeps what a killed run left):

1. with ``features: embed`` (the default) no image is read: the features of
   ``embed/features.zarr`` are imported into the database (:mod:`merg3r_flow.backends.colmap_db`)
   and its verified matches are handed on to ``match`` (``SubsetPrediction.matches``); with
   ``features: sift`` each image is loaded EXIF-oriented, downscaled to ``sfm_max_side``,
   written as PNG and COLMAP extracts its own SIFT;
2. one shared camera when all images have the same size and EXIF camera, else one per image;
3. matching and two-view geometric verification of all pairs (``T <= exhaustive_max_images``)
   or of each image with its most similar ones by global descriptor
   (:mod:`merg3r_flow.backends.colmap_pairs`);
4. incremental or global (GLOMAP) mapping (``auto``, the default: incremental, then global
   too if incremental registered fewer than ``global_below`` of the images, see
   :func:`mapping_plan`); when a mapping splits the
   subset into several models, those that the subset's verified matches tie to the largest by
   a Sim(3) are joined to it (:mod:`merg3r_flow.backends.colmap_merge`); the joined model with
   most registered images wins, images outside it are unregistered;
5. conversion (:mod:`merg3r_flow.backends.colmap_convert`): poses, pinhole intrinsics at the
   prediction resolution and sparse z-depth/confidence maps from the triangulated points
   (each point observed by a frame is projected into its nearest pixel, the nearest depth wins;
   confidence from track length and reprojection error);
6. with ``dense.enabled``, plane-sweep stereo on the CPU (:mod:`merg3r_flow.mvs`) fills the
   pixels between the sparse points with dense depth and confidence, from the registered frames
   and the sparse model (the images are read once more, at the stereo grid).

A subset where no model can be built returns :func:`empty_prediction` (all unregistered).
With SIMPLE_RADIAL cameras the contract's K is the pinhole part and the distortion is recorded
in ``info`` (``k1_max_abs``: largest |k1|; ``k1_max_disp_px``: the largest radial displacement
it causes at the image corner, in prediction pixels).
"""

from __future__ import annotations

import math
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.backends.base import (
    SubsetInput,
    SubsetMatches,
    SubsetPrediction,
    empty_prediction,
    resize_crop_affine,
)
from merg3r_flow.backends.colmap_convert import (
    SparseModel,
    compose_affine,
    invert_affine,
    prediction_layout,
    radial_corner_displacement,
    read_sparse_model,
    sparse_depth_maps,
    transfer_intrinsics,
)
from merg3r_flow.backends.colmap_db import (
    DatabaseImages,
    database_images,
    join_cameras,
    keep_verified_pairs,
    read_verified_matches,
    split_shared_camera,
    write_feature_database,
    write_pair_matches,
)
from merg3r_flow.backends.colmap_merge import (
    MergeOptions,
    MergeRecord,
    merge_models,
    model_rank,
)
from merg3r_flow.backends.colmap_pairs import select_pairs, write_pairs_file
from merg3r_flow.errors import UserError
from merg3r_flow.features.base import Features
from merg3r_flow.imageio import ExifCamera, exif_camera
from merg3r_flow.mvs.subset import MvsOptions, SparseInput, dense_depth_maps, merge_sparse_dense

if TYPE_CHECKING:
    import pycolmap

NAME = "colmap"


class Options(BaseModel):
    """Options of the ``colmap`` backend."""

    model_config = ConfigDict(extra="forbid")

    features: Literal["embed", "sift"] = Field(
        "embed",
        description="'embed' (default): import the local features embed extracted (no second "
        "extraction; SIFT matched by COLMAP's matcher, other features by LightGlue) and hand "
        "the verified matches on to match; 'sift': COLMAP's own SIFT extraction at "
        "sfm_max_side (a second extraction, and match then matches every pair again)",
    )
    sfm_max_side: int = Field(
        1600, ge=64, le=8192, description="features 'sift': longest side (px) given to COLMAP"
    )
    max_num_features: int = Field(
        8192, ge=64, le=65536, description="features 'sift': most SIFT features per image"
    )
    camera_model: Literal["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL"] = Field(
        "SIMPLE_RADIAL",
        description="COLMAP camera model estimated; the contract is pinhole: with SIMPLE_RADIAL "
        "or RADIAL, K is its pinhole part and the distortion goes to info (SIMPLE_RADIAL, the "
        "default, fits consumer and phone photos that SIMPLE_PINHOLE cannot)",
    )
    shared_camera: Literal["auto", "single", "per_image"] = Field(
        "auto",
        description="one camera for the subset or one per image; auto: one when every image "
        "has the same size and the same EXIF camera (make, model, focal length), else one per "
        "image; without EXIF, one per image after all if mapping with one builds no model",
    )
    exif_focal_prior: bool = Field(
        True,
        description="start each camera at its EXIF 35 mm-equivalent focal length, as a prior "
        "(where the images carry one)",
    )
    pairing: Literal["auto", "exhaustive", "retrieval", "window"] = Field(
        "auto",
        description="pairs to match inside the subset: all ('exhaustive'), each image with its "
        "retrieval_k most similar images by global descriptor ('retrieval'), a window along "
        "the subset order ('window': only for subsets that are video segments), or auto: "
        "exhaustive up to exhaustive_max_images, retrieval above",
    )
    exhaustive_max_images: int = Field(
        70,
        ge=2,
        description="auto pairing matches all pairs up to this many images (2,415 pairs), "
        "retrieval above: an 88-frame walk-through subset matched 1,724 retrieval pairs "
        "instead of 3,828 and mapped as accurately (BENCHMARKS.md, A 500-frame walk-through with "
        "retrieval pairs)",
    )
    retrieval_k: int = Field(
        20,
        ge=1,
        description="retrieval pairing: partners chosen per image by similarity; 20 (1,172 "
        "pairs in a 96-frame walk-through subset) matched and mapped it in 69 s instead of 87 s "
        "with 30 (1,683 pairs), equally accurate (BENCHMARKS.md, Retrieval partners inside a "
        "subset)",
    )
    window: int = Field(
        10, ge=1, description="window pairing: match each image with the next `window` ones"
    )
    min_num_inliers: int = Field(
        15, ge=5, description="fewest verified inlier matches for a pair to be used"
    )
    verify_shared_focal: bool = Field(
        True,
        description="two-view verification in a subset mapped with one shared camera: true "
        "(default): COLMAP's shared-focal solver (it runs when both images have the same "
        "camera and no focal prior); false: a fundamental matrix per pair, as COLMAP does for "
        "separate cameras (each image verified with its own copy of the camera, the copies "
        "joined again before mapping): faster (temple_ring, fountain_p11, fox, lego_synthetic "
        "verified in 1.5 / 2.0 / 64 / 9.1 s instead of 2.4 / 2.6 / 88 / 15.5 s at the same "
        "AUC@30) but weaker where the views are near-planar: a wall-facing subset of a "
        "2,000-frame walk kept 59 instead of 81 of 100 frames (BENCHMARKS.md, Two-view "
        "verification with one shared camera)",
    )
    verify_prefilter: Literal["auto", "always", "never"] = Field(
        "auto",
        description="with verify_shared_focal: first verify the pairs with a fundamental "
        "matrix per pair (COLMAP's cheap test; matches that fit an essential matrix with the "
        "shared focal length fit a fundamental matrix too), then run the shared-focal solver "
        "on only the pairs that passed, so that pairs which do not overlap (where that solver "
        "runs all its RANSAC trials) are dropped cheaply. auto (default): when every pair of "
        "the subset is matched (exhaustive pairing), where such pairs are many. Verification "
        "alone, the same verified pairs and inliers: temple_ring 0.45 s instead of 1.08, "
        "fountain_p11 1.04 instead of 1.23, fox 35 instead of 66; a 96-frame walk subset's "
        "1,110 retrieval pairs 40.3 s instead of 35.2, hence not there (BENCHMARKS.md, "
        "Two-view verification with one shared camera)",
    )
    mapper: Literal["auto", "incremental", "global"] = Field(
        "auto",
        description="COLMAP mapping. auto (default): incremental, then global (GLOMAP) too when "
        "incremental registers fewer than global_below of the subset's images, keeping the "
        "model with more registered images. 'global': GLOMAP, incremental where it builds no "
        "model. 'incremental': incremental only (measurements in BENCHMARKS.md)",
    )
    global_below: float = Field(
        0.9,
        ge=0.0,
        le=1.0,
        description="mapper auto: the share of the subset's images below which incremental "
        "mapping's model is not kept without trying global mapping too (1.0: whenever an image "
        "is left out; the images a kept model leaves out are registered later by track). A "
        "96-frame subset where incremental left 2 out: global mapping registered all 96 but "
        "bent (AUC@30 58.3 against 90.9); one where it left 25 out: global 96/96 at 99.98 "
        "(BENCHMARKS.md, The real pipeline at scale)",
    )
    ba_ignore_redundant_points: bool = Field(
        True,
        description="incremental mapping: global bundle adjustments leave out the points that "
        "add little to their frames' coverage (COLMAP's ba_global_ignore_redundant_points3D, "
        "off in COLMAP itself); an 88-frame walk-through subset mapped in 218 s instead of "
        "336 s, equally accurate (BENCHMARKS.md, A 500-frame walk-through with retrieval pairs)",
    )
    mapping_ba: Literal["auto", "light", "colmap"] = Field(
        "auto",
        description="incremental mapping's own bundle adjustments: 'light': fewer and shorter "
        "ones (LIGHT_MAPPING_BA: a global adjustment after 32% growth instead of 10%, at most "
        "2 refinement rounds and 20 iterations, local ones 12 iterations and 1 round), since "
        "bundle-adjust refines every camera and point afterwards (a 96-frame walk-through "
        "subset mapped in 154 s instead of 302 s, 96/96 at the same accuracy); 'colmap': "
        "COLMAP's own; 'auto' (default): light for a subset mapped with one shared camera, "
        "colmap for one camera per image, whose focal lengths need COLMAP's frequent global "
        "adjustments (internet-like photos, light: 1 of 37 left out, the global mapper's model "
        "kept, AUC@30 98.6 instead of 100; BENCHMARKS.md, Lighter bundle adjustment inside "
        "subsets)",
    )
    min_model_size: int = Field(
        3, ge=2, description="fewest registered images for a reconstruction to count"
    )
    depth_max_side: int = Field(
        384, ge=16, le=4096, description="longest side (px) of the sparse depth maps"
    )
    confidence_sigma_px: float = Field(
        1.0,
        gt=0.0,
        description="reprojection error (px) at which a point's confidence drops to "
        "exp(-1/2) of that of an error-free point",
    )
    merge: MergeOptions = Field(
        default_factory=MergeOptions,
        description="join the models a subset's mapping splits into, through the subset's "
        "verified matches (merge.enabled; options of merg3r_flow.backends.colmap_merge)",
    )
    dense: MvsOptions = Field(
        default_factory=MvsOptions,
        description="dense depth by CPU plane-sweep stereo between the sparse points "
        "(dense.enabled; options of merg3r_flow.mvs.subset.MvsOptions)",
    )
    seed: int = Field(0, ge=0, description="random seed of RANSAC and the mapper")
    num_threads: int = Field(
        -1,
        ge=-1,
        description="CPU threads for COLMAP; <= 0 (default): every CPU this process may use "
        "(its affinity mask, e.g. a SLURM allocation), fast but not bitwise reproducible; 1 is "
        "bitwise reproducible",
    )
    max_runtime_seconds: float | None = Field(
        None, gt=0.0, description="stop incremental mapping after this long (None: no limit)"
    )
    colmap_log: bool = Field(
        False, description="show COLMAP's own progress log (otherwise only its errors)"
    )

    @property
    def reads_local_features(self) -> bool:
        """Whether the subset's result depends on embed's local features (see SubsetInput)."""
        return self.features == "embed"


#: ``IncrementalPipelineOptions`` of ``mapping_ba='light'``: COLMAP's defaults are 1.1 (a global
#: adjustment each time the model grew by 10% in frames or points), 5 global and 2 local
#: refinement rounds, and no iteration limit of their own
LIGHT_MAPPING_BA: dict[str, float | int] = {
    "ba_global_frames_ratio": 1.32,
    "ba_global_points_ratio": 1.32,
    "ba_global_max_refinements": 2,
    "ba_global_max_num_iterations": 20,
    "ba_local_max_refinements": 1,
    "ba_local_max_num_iterations": 12,
}


def _threads(requested: int) -> int:
    """COLMAP's thread count: ``requested`` when >= 1, else the CPUs this process may run on
    (not COLMAP's -1, which takes every core of the node even under a SLURM allocation)."""
    from merg3r_flow.devices import usable_cpus

    return requested if requested >= 1 else usable_cpus()


def mapping_plan(option: str) -> tuple[tuple[str, ...], bool]:
    """The mappers that may run on a subset, in order, and whether a later one also runs when
    an earlier one's model leaves images unregistered (else only when it built no model).

    ``auto``: incremental first, then global (GLOMAP) too when incremental registers fewer
    than ``Options.global_below`` of the images; the model with more registered images is
    kept. On contiguous subsets (``partition.strategy`` sliding, the default for this backend)
    incremental mapping often splits a stretch of the pseudo-video into two models, which
    GLOMAP's global rotation and position averaging keeps in one (BENCHMARKS.md, "Divide and
    conquer"). ``global``: GLOMAP, incremental when it builds no model. ``incremental``:
    incremental only.
    """
    if option == "incremental":
        return ("incremental",), False
    if option == "global":
        return ("global", "incremental"), False
    return ("incremental", "global"), True


def describe_merge(mapper: str, records: list[MergeRecord], enabled: bool) -> str:
    """One line on the models a mapping split a subset into and which of them were joined."""
    sizes = ", ".join(str(r.images) for r in records)
    head = f"{mapper} mapping built {len(records)} models ({sizes} images)"
    if not enabled:
        return f"{head}; the largest kept (merge.enabled: false)"
    joined = [r for r in records if r.merged and r.correspondences]
    left = [r for r in records if not r.merged]
    parts = []
    if joined:
        parts.append(
            f"{len(joined)} joined to the largest ("
            + ", ".join(f"{r.inliers}/{r.correspondences}" for r in joined)
            + " matched points agreeing)"
        )
    if left:
        parts.append(
            f"{len(left)} left out ("
            + ", ".join(f"{r.inliers}/{r.correspondences}" for r in left)
            + " agreeing; a frame of theirs stays unregistered here)"
        )
    return f"{head}: " + "; ".join(parts)


def _pycolmap() -> ModuleType:
    """The pycolmap module (imported lazily: it is only needed when this backend runs)."""
    try:
        import pycolmap
    except ImportError as exc:  # pragma: no cover - pycolmap is a core dependency
        raise UserError(
            "the colmap backend needs pycolmap; install it with `pip install pycolmap`"
        ) from exc
    return pycolmap


def _version() -> str:
    return f"pycolmap {_pycolmap().__version__}"


class Backend:
    """Local SfM of one subset with pycolmap (see the module docstring)."""

    name = NAME

    def __init__(self, options: Options) -> None:
        self.options = options

    def predict(self, subset: SubsetInput, device: str | None = None) -> SubsetPrediction:
        """Reconstruct ``subset``; never raises because no model could be built (all frames
        are then unregistered). ``device`` ``cuda*`` uses COLMAP's GPU SIFT when pycolmap was
        built with CUDA; otherwise everything runs on the CPU."""
        t = len(subset)
        h, w, pred_from_orig = prediction_layout(subset.sizes, self.options.depth_max_side)
        if t < 2:
            return self._empty(t, h, w, pred_from_orig, "fewer than 2 images")
        pycolmap = _pycolmap()
        previous_level = pycolmap.logging.minloglevel
        if not self.options.colmap_log:
            pycolmap.logging.minloglevel = 2  # errors only
        tmp = Path(tempfile.mkdtemp(prefix="merg3r-colmap-", dir=subset.scratch_dir))
        try:
            return self._run(subset, device, tmp, h, w, pred_from_orig)
        finally:
            pycolmap.logging.minloglevel = previous_level
            shutil.rmtree(tmp, ignore_errors=True)

    def _empty(
        self, t: int, h: int, w: int, pred_from_orig: np.ndarray, reason: str
    ) -> SubsetPrediction:
        pred = empty_prediction(t, h, w, NAME, _version())
        pred.pred_from_orig = pred_from_orig
        pred.info = {"num_registered": 0, "failure": reason}
        return pred

    def _run(
        self,
        subset: SubsetInput,
        device: str | None,
        tmp: Path,
        h: int,
        w: int,
        pred_from_orig: np.ndarray,
    ) -> SubsetPrediction:
        pycolmap = _pycolmap()
        opt = self.options
        t = len(subset)
        start = time.perf_counter()
        pycolmap.set_random_seed(opt.seed)
        image_dir = tmp / "images"
        image_dir.mkdir()
        shared, extractor = (
            _shared_features(subset) if opt.features == "embed" else (None, "colmap-sift")
        )
        if shared is not None:  # embed's features, at original resolution: no image written
            sfm_sizes = np.asarray([f.image_size for f in shared], np.int64).reshape(t, 2)
        else:
            names, sfm_sizes = _write_sfm_images(subset, image_dir, opt.sfm_max_side)
        orig = np.asarray(subset.sizes, np.float64).reshape(t, 2)
        sfm_from_orig = np.stack(
            [
                resize_crop_affine(sw / ow, sh / oh)
                for (ow, oh), (sw, sh) in zip(orig.tolist(), sfm_sizes.tolist(), strict=True)
            ]
        )
        database = tmp / "database.db"
        use_gpu = bool(device and device.startswith("cuda") and pycolmap.has_cuda)
        same_size = bool(np.all(sfm_sizes == sfm_sizes[0]))
        exif = [exif_camera(p) for p in subset.paths]
        one_camera = same_size and len({e.identity for e in exif}) == 1
        # one camera only because nothing says otherwise (no EXIF): if mapping then builds no
        # model, each image gets its own camera and mapping runs again, as COLMAP's own
        # CameraMode.AUTO would have started (6 consecutive views of a 12-frame orbit: 0
        # registered with one shared camera, 6 with one per image; a 24-frame room orbit the
        # other way round: median rotation error 0.2 against 27 degrees)
        guessed = one_camera and all(e.focal_mm is None and e.focal_35mm is None for e in exif)
        single = opt.shared_camera == "single" or (opt.shared_camera == "auto" and one_camera)
        if opt.shared_camera == "single" and not same_size:
            raise UserError(
                f"colmap backend: shared_camera='single' but subset {subset.subset_id} has "
                "images of different sizes; use shared_camera='auto' or 'per_image'"
            )
        if shared is not None:
            db_images = write_feature_database(
                pycolmap, database, shared, opt.camera_model, single, extractor == "sift"
            )
            names = db_images.names
        else:
            reader = pycolmap.ImageReaderOptions()
            reader.camera_model = opt.camera_model
            extraction = pycolmap.FeatureExtractionOptions()
            extraction.num_threads = _threads(opt.num_threads)
            extraction.use_gpu = use_gpu
            extraction.max_image_size = int(sfm_sizes.max())
            extraction.sift.max_num_features = opt.max_num_features
            pycolmap.extract_features(
                database,
                image_dir,
                image_names=names,
                camera_mode=pycolmap.CameraMode.SINGLE if single else pycolmap.CameraMode.PER_IMAGE,
                reader_options=reader,
                extraction_options=extraction,
                device=pycolmap.Device.cuda if use_gpu else pycolmap.Device.cpu,
            )
        num_priors = (
            _set_focal_priors(pycolmap, database, names, exif, sfm_sizes, single)
            if opt.exif_focal_prior
            else 0
        )
        extract_s = time.perf_counter() - start
        pairs = select_pairs(
            t, opt.pairing, opt.exhaustive_max_images, opt.window,
            subset.descriptors, opt.retrieval_k,
        )  # fmt: skip
        pairs_path = tmp / "pairs.txt"
        write_pairs_file(pairs_path, names, pairs)
        subset.say(
            f"matching {len(pairs):,} pairs of {t} images ({extractor}, {opt.pairing} pairing)"
        )
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = _threads(opt.num_threads)
        matching.use_gpu = use_gpu
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(pairs_path)
        verification = pycolmap.TwoViewGeometryOptions()
        verification.min_num_inliers = opt.min_num_inliers
        verification.ransac.random_seed = opt.seed
        # the shared-focal solver costs more per pair than a fundamental matrix (see the
        # options): one camera per image while verifying, for every pair (verify_shared_focal
        # false) or as the first pass of verify_prefilter; the solver runs only for one
        # shared camera without a focal prior (with one, COLMAP fits an essential matrix)
        shared_focal = single and t > 1 and num_priors == 0
        per_pair_f = shared_focal and not opt.verify_shared_focal
        prefilter = (
            shared_focal
            and opt.verify_shared_focal
            and (
                opt.verify_prefilter == "always"
                or (opt.verify_prefilter == "auto" and len(pairs) == t * (t - 1) // 2)
            )
        )
        passed: list[str] = []
        if per_pair_f or prefilter:
            split_shared_camera(pycolmap, database)
        if shared is not None and extractor != "sift":  # learned features: our LightGlue
            _match_learned(pycolmap, database, db_images, shared, pairs, extractor, device)
            pycolmap.verify_matches(database, pairs_path, options=verification)
        else:
            pycolmap.match_image_pairs(
                database,
                matching_options=matching,
                pairing_options=pairing,
                verification_options=verification,
                device=pycolmap.Device.cuda if use_gpu else pycolmap.Device.cpu,
            )
        if per_pair_f or prefilter:
            join_cameras(pycolmap, database)
        if prefilter:  # the pairs that passed, again with the shared-focal solver
            passed = keep_verified_pairs(pycolmap, database, opt.min_num_inliers)
            passed_path = tmp / "passed_pairs.txt"
            passed_path.write_text("".join(passed))
            if passed:
                pycolmap.verify_matches(database, passed_path, options=verification)
        verification_kind = (
            "per-pair fundamental" if per_pair_f
            else f"shared focal on the {len(passed):,} pairs a per-pair fundamental passed"
            if prefilter
            else "shared focal" if shared_focal
            else "COLMAP's own (one camera per image or a focal prior)"
        )  # fmt: skip
        verified = (
            read_verified_matches(pycolmap, database, db_images, opt.min_num_inliers)
            if shared is not None
            else None
        )
        handed_on = (
            SubsetMatches(
                pairs,
                [verified.get((i, j), np.zeros((0, 2), np.int32)) for i, j in pairs.tolist()],
            )
            if verified is not None
            else None
        )
        num_verified = _num_verified_pairs(pycolmap, database)
        features_s = time.perf_counter() - start
        if num_verified == 0:
            empty = self._empty(t, h, w, pred_from_orig, "no image pair passed verification")
            empty.matches = handed_on
            return empty
        out_dir = tmp / "sparse"
        out_dir.mkdir()
        mappers, until_complete = mapping_plan(opt.mapper)
        subset.say(
            f"{num_verified:,} pairs verified in {features_s - extract_s:.1f} s; "
            f"{mappers[0]} mapping"
        )
        min_size = min(opt.min_model_size, t)  # two images are a model of a 2-image scene
        index_of_name = {name: i for i, name in enumerate(names)}
        merge_matches = verified

        def assemble(
            models: list[pycolmap.Reconstruction], mapper: str
        ) -> tuple[SparseModel, list[MergeRecord]]:
            nonlocal merge_matches
            sparse = [
                read_sparse_model(r, index_of_name, t, opt.confidence_sigma_px) for r in models
            ]
            if len(sparse) > 1 and opt.merge.enabled and merge_matches is None:
                merge_matches = read_verified_matches(
                    pycolmap, database, database_images(pycolmap, database, names),
                    opt.min_num_inliers,
                )  # fmt: skip
            joined, records = merge_models(pycolmap, sparse, merge_matches or {}, opt.merge)
            if len(records) > 1:
                subset.say(describe_merge(mapper, records, opt.merge.enabled))
            return joined, records

        sparse, mapper, records = self._map_best(
            pycolmap, database, image_dir, out_dir, mappers, until_complete, min_size, subset,
            single, assemble,
        )  # fmt: skip
        if sparse is None and single and guessed and opt.shared_camera == "auto" and t > 1:
            subset.say("no model with one shared camera; one camera per image")
            split_shared_camera(pycolmap, database)
            single = False
            sparse, mapper, records = self._map_best(
                pycolmap, database, image_dir, out_dir, mappers, until_complete, min_size, subset,
                single, assemble,
            )  # fmt: skip
            mapper = f"{mapper}, per-image cameras"
        if sparse is None:
            reason = f"{mapper} mapping built no model of {min_size} or more images"
            empty = self._empty(t, h, w, pred_from_orig, reason)
            empty.matches = handed_on
            return empty
        reg = sparse.registered
        pred_from_sfm = compose_affine(pred_from_orig, invert_affine(sfm_from_orig))
        K_pred = np.full((t, 3, 3), np.nan)
        K_pred[reg] = transfer_intrinsics(sparse.K_sfm[reg], pred_from_sfm[reg])
        depth, conf = sparse_depth_maps(sparse, K_pred, h, w)
        dense_info: dict[str, float | int | str] = {}
        if opt.dense.enabled:
            subset.say(f"dense depth of {int(reg.sum())} registered frames")
            stereo = SparseInput(
                registered=reg,
                cam_from_world=sparse.cam_from_world,
                K=K_pred,
                k1=np.where(reg, sparse.k1, 0.0),
                points=sparse.points,
                obs_frame=sparse.obs_frame,
                obs_point=sparse.obs_point,
            )
            dense_depth, dense_conf, dense_info = dense_depth_maps(
                subset.paths, subset.sizes, pred_from_orig, h, w, stereo, opt.dense, subset.say
            )
            depth, conf = merge_sparse_dense(depth, conf, dense_depth, dense_conf)
        else:
            subset.say(
                f"depth from {len(sparse.points):,} triangulated points only (dense stereo off; "
                "infer-subset.backend_options.dense.enabled: true in merg3r.yaml, or that --set "
                "with merg3r run, turns it on)"
            )
        k1 = sparse.k1[reg]
        disp_px = radial_corner_displacement(k1, K_pred[reg], h, w)
        prediction = SubsetPrediction(
            cam_from_world=sparse.cam_from_world,
            K=K_pred,
            pred_from_orig=pred_from_orig,
            depth=depth,
            confidence=conf,
            registered=reg,
            model=NAME,
            version=_version(),
            matches=handed_on,
            info={
                "num_registered": int(reg.sum()),
                "num_points": len(sparse.points),
                "num_pairs": len(pairs),
                "num_verified_pairs": int(num_verified),
                "mean_reprojection_error_px": float(sparse.mean_reprojection_error),
                "camera_model": opt.camera_model,
                "cameras": 1 if single else t,
                "mapping_ba": "light" if self.light_ba(single) else "colmap",
                "exif_focal_priors": int(num_priors),
                "mapper": mapper,
                "models_built": len(records),
                "models_joined": sum(r.merged for r in records) - 1,
                "features": extractor,
                "k1_max_abs": float(np.max(np.abs(k1))),
                "k1_max_disp_px": float(np.max(disp_px)),
                "extract_seconds": float(extract_s),
                "match_seconds": float(features_s - extract_s),
                "verification": verification_kind,
                "seconds": float(time.perf_counter() - start),
                **dense_info,
            },
        )
        return prediction

    def _map_best(
        self,
        pycolmap: ModuleType,
        database: Path,
        image_dir: Path,
        out_dir: Path,
        mappers: tuple[str, ...],
        until_complete: bool,
        min_size: int,
        subset: SubsetInput,
        single: bool,
        assemble: Callable[
            [list[pycolmap.Reconstruction], str], tuple[SparseModel, list[MergeRecord]]
        ],
    ) -> tuple[SparseModel | None, str, list[MergeRecord]]:
        """Run ``mappers`` in order (see :func:`mapping_plan`); each run's models of
        ``min_size`` images or more are joined by ``assemble`` (see
        :mod:`~merg3r_flow.backends.colmap_merge`), and the joined model with the most
        registered images is kept (then points; the earlier mapper on a tie). The next mapper
        runs when none built a model, or, with ``until_complete``, while the best one registers
        fewer than ``global_below`` of the subset's images. ``single``: the subset's images
        share one camera (for ``mapping_ba: auto``).

        Returns:
            the model (None: none of ``min_size`` images), what built it ("incremental",
            "global", "global, after incremental" when an earlier mapper's model was worse),
            and the fate of each model that run built.
        """
        t = len(subset)
        # registered images that end the plan (the 1e-9: 0.55 * 100 is 55.00000000000001)
        enough = math.ceil(self.options.global_below * t - 1e-9)
        best: SparseModel | None = None
        best_rank = (0, 0)
        records: list[MergeRecord] = []
        label = " then ".join(mappers)  # what was tried, if nothing is built
        for k, mapper in enumerate(mappers):
            if best is not None and (not until_complete or best_rank[0] >= enough):
                break
            if k > 0:
                subset.say(
                    f"{mappers[k - 1]} mapping built no model; {mapper} mapping"
                    if best is None
                    else f"{mappers[k - 1]} mapping registered {best_rank[0]} of {t} "
                    f"images; {mapper} mapping too"
                )
            shutil.rmtree(out_dir, ignore_errors=True)
            out_dir.mkdir()
            models = self._map(
                pycolmap, database, image_dir, out_dir, mapper, min_size, self.light_ba(single)
            )
            built = [r for r in models.values() if r.num_reg_images() >= min_size]
            if not built:
                continue
            candidate, fates = assemble(built, mapper)
            rank = model_rank(candidate)
            if best is None or rank > best_rank:
                best, best_rank, records = candidate, rank, fates
                label = mapper if k == 0 else f"{mapper}, after {', '.join(mappers[:k])}"
        return best, label, records

    def light_ba(self, single: bool) -> bool:
        """Whether incremental mapping runs ``LIGHT_MAPPING_BA`` (``mapping_ba``; ``single``:
        the subset is mapped with one shared camera)."""
        choice = self.options.mapping_ba
        return choice == "light" or (choice == "auto" and single)

    def _map(
        self,
        pycolmap: ModuleType,
        database: Path,
        image_dir: Path,
        out_dir: Path,
        mapper: str,
        min_model_size: int,
        light_ba: bool = False,
    ) -> dict[int, pycolmap.Reconstruction]:
        """Run ``mapper`` (incremental with ``LIGHT_MAPPING_BA`` when ``light_ba``); returns
        COLMAP's reconstructions by index (maybe none)."""
        opt = self.options
        if mapper == "global":
            options = pycolmap.GlobalPipelineOptions()
            options.num_threads = _threads(opt.num_threads)
            options.random_seed = opt.seed
            options.min_model_size = min_model_size
            options.mapper.num_threads = _threads(opt.num_threads)
            options.mapper.random_seed = opt.seed
            options.mapper.rotation_averaging.random_seed = opt.seed
            options.mapper.global_positioning.random_seed = opt.seed
            options.mapper.global_positioning.use_gpu = False
            options.mapper.bundle_adjustment.ceres.use_gpu = False
            return pycolmap.global_mapping(database, image_dir, out_dir, options=options)
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = _threads(opt.num_threads)
        options.random_seed = opt.seed
        options.min_model_size = min_model_size
        options.extract_colors = False
        options.mapper.num_threads = _threads(opt.num_threads)
        options.mapper.random_seed = opt.seed
        options.triangulation.random_seed = opt.seed
        options.mapper.ba_global_ignore_redundant_points3D = opt.ba_ignore_redundant_points
        if light_ba:
            for name, value in LIGHT_MAPPING_BA.items():
                setattr(options, name, value)
        if opt.max_runtime_seconds is not None:
            options.max_runtime_seconds = opt.max_runtime_seconds
        return pycolmap.incremental_mapping(database, image_dir, out_dir, options=options)


def _shared_features(subset: SubsetInput) -> tuple[list[Features], str]:
    """The subset's images' features from embed's store, in subset order, and the extractor
    that wrote them (sift, aliked, disk, superpoint)."""
    from merg3r_flow.features.store import FeatureStore

    if subset.features_path is None or not Path(subset.features_path).exists():
        raise UserError(
            f"colmap backend: subset {subset.subset_id} has no local features from embed "
            f"({subset.features_path}); rerun `merg3r embed`, or set "
            "infer-subset.backend_options.features=sift"
        )
    store = FeatureStore(subset.features_path, cache=1)
    missing = [int(i) for i in subset.image_ids if int(i) not in store]
    if missing:
        raise UserError(
            f"colmap backend: images {missing[:5]} of subset {subset.subset_id} have no "
            f"features in {subset.features_path}; rerun `merg3r embed`"
        )
    features = [store.features(int(i)) for i in subset.image_ids]
    return features, str(store.attrs.extractor)


def _match_learned(
    pycolmap: ModuleType,
    database: Path,
    images: DatabaseImages,
    features: list[Features],
    pairs: np.ndarray,
    extractor: str,
    device: str | None,
) -> None:
    """Match learned features of ``pairs`` with our matcher (LightGlue for aliked/disk) and
    write the putative matches for COLMAP's verification."""
    from merg3r_flow.features.base import resolve_torch_device
    from merg3r_flow.matching import make_matcher
    from merg3r_flow.matching.matchers import MatcherOptions

    matcher = make_matcher(extractor, MatcherOptions(device=resolve_torch_device(device or "auto")))
    matches = [matcher.match(features[i], features[j]).indices for i, j in pairs.tolist()]
    write_pair_matches(pycolmap, database, images, pairs, matches)


def _num_verified_pairs(pycolmap: ModuleType, database: Path) -> int:
    db = pycolmap.Database.open(str(database))
    try:
        return int(db.num_verified_image_pairs())
    finally:
        db.close()


def _set_focal_priors(
    pycolmap: ModuleType,
    database: Path,
    names: list[str],
    exif: list[ExifCamera],
    sfm_sizes: np.ndarray,
    single: bool,
) -> int:
    """Set each camera's focal length to its images' EXIF 35 mm-equivalent focal length (at the
    SfM resolution) and mark it as a prior; returns how many cameras got one. The PNGs given to
    COLMAP carry no EXIF, so COLMAP itself would only guess (1.2 x the longest side)."""
    focal = [e.focal_px(int(w), int(h)) for e, (w, h) in zip(exif, sfm_sizes.tolist(), strict=True)]
    db = pycolmap.Database.open(str(database))
    try:
        by_camera: dict[int, list[float]] = {}
        for name, f in zip(names, focal, strict=True):
            if f is not None:
                image = db.read_image_with_name(name)
                by_camera.setdefault(int(image.camera_id), []).append(f)
        if single and len(by_camera) == 1 and len(next(iter(by_camera.values()))) < len(names):
            return 0  # a shared camera with EXIF on only some images: no trustworthy prior
        for camera_id, values in by_camera.items():
            camera = db.read_camera(camera_id)
            params = np.asarray(camera.params, np.float64).copy()
            params[list(camera.focal_length_idxs())] = float(np.median(values))
            camera.params = params
            camera.has_prior_focal_length = True
            db.update_camera(camera)
        return len(by_camera)
    finally:
        db.close()


def _write_sfm_images(
    subset: SubsetInput, image_dir: Path, max_side: int
) -> tuple[list[str], np.ndarray]:
    """Write the subset's images (EXIF-oriented, downscaled to ``max_side``) as PNGs named by
    subset position; returns the names and the [T, 2] (width, height) written."""
    from PIL import Image

    from merg3r_flow.imageio import load_rgb

    names: list[str] = []
    sizes: list[tuple[int, int]] = []
    for i, path in enumerate(subset.paths):
        rgb = load_rgb(path, max_side=max_side)
        name = f"{i:06d}.png"
        Image.fromarray(rgb).save(image_dir / name, compress_level=1)
        names.append(name)
        sizes.append((rgb.shape[1], rgb.shape[0]))
    return names, np.asarray(sizes, np.int64)
