"""Options of the bundle adjustment (shared by both solvers and the ``bundle-adjust`` stage)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.errors import ConfigError

#: the number of iterations of each solver when ``iterations`` is not given: Adam's steps of
#: the paper; Levenberg-Marquardt converges in far fewer (measured in BENCHMARKS.md,
#: "Bundle adjustment"), each costing a sparse Schur-complement solve.
DEFAULT_ITERATIONS: dict[str, int] = {"adam": 300, "lm": 20, "ceres": 300}
#: ``solver: auto`` takes lm up to this many kept observations (about 4 GB), adam beyond.
LM_MAX_OBSERVATIONS = 2_000_000


class BAOptions(BaseModel):
    """What to optimise, with which objective and solver.

    Units: residuals, ``power_eps``, ``loss_scale`` and ``prefilter_px`` are pixels of the
    original images; the learning rate acts on the normalised parameters of
    :mod:`merg3r_flow.bundle.params` (rotation deltas in radians, positions in units of the
    median camera-to-centroid distance, log focal lengths, principal-point offsets in focal
    lengths, ``k1`` as is), so one rate suits every group.
    """

    model_config = ConfigDict(extra="forbid")

    solver: Literal["auto", "adam", "lm", "ceres"] = Field(
        "auto",
        description="'lm': Levenberg-Marquardt on the paper's objective (confidence weights and "
        "loss kept; numpy, about 2 KB of memory per observation); 'adam': the paper's gradient "
        "descent (PyTorch, about 0.5 KB per observation); 'auto': lm up to "
        "2,000,000 kept observations, adam beyond; 'ceres': pycolmap's Levenberg-Marquardt "
        "bundle adjustment on the same problem (no confidence weights)",
    )
    iterations: int | None = Field(
        None,
        ge=1,
        description="adam: gradient steps (default 300); lm: most Levenberg-Marquardt "
        "iterations (default 20); ceres: most Levenberg-Marquardt iterations (default 300)",
    )
    lr: float = Field(3e-3, gt=0.0, description="Adam learning rate (normalised parameters)")
    schedule: Literal["cosine", "constant"] = Field(
        "cosine", description="learning-rate schedule: cosine annealing to 0, or constant"
    )
    loss: Literal["power", "squared", "huber", "cauchy"] = Field(
        "power",
        description="per-observation loss of the pixel error r: 'power' (r^2 + eps^2)^(power/2) "
        "(the paper's ||.||^0.5), 'squared' r^2, 'huber' or 'cauchy' with loss_scale",
    )
    power: float = Field(0.5, gt=0.0, le=2.0, description="exponent lambda of the power loss")
    power_eps: float = Field(
        0.1, gt=0.0, description="smoothing of the power loss at zero error, pixels"
    )
    loss_scale: float = Field(
        1.0,
        gt=0.0,
        description="huber/cauchy threshold, pixels (ceres also uses it for 'power', as cauchy)",
    )
    prefilter_px: float | None = Field(
        None, gt=0.0, description="drop observations whose initial error exceeds this, pixels"
    )
    camera_model: Literal["PINHOLE", "SIMPLE_RADIAL"] = Field(
        "PINHOLE",
        description="PINHOLE (fx, fy, cx, cy) or SIMPLE_RADIAL (f, cx, cy, k1; COLMAP's model)",
    )
    square_pixels: bool = Field(
        True,
        description="PINHOLE: one focal scale per intrinsics group, fx / fy kept at their "
        "starting ratio (false: fx and fy refined separately, a direction that a narrow field "
        "of view barely constrains); ceres: SIMPLE_PINHOLE, f = sqrt(fx fy)",
    )
    shared_intrinsics: bool | Literal["auto"] = Field(
        "auto",
        description="'auto': one set of intrinsics per physical camera (the images of one size "
        "and one EXIF make, model and focal length, or of one size without EXIF: what the "
        "colmap backend maps as one camera); true: one set for all images (one size); false: "
        "one per image (a focal-depth freedom per camera that the scene must constrain)",
    )
    auto_focal_spread: float = Field(
        0.1,
        ge=0.0,
        description="'auto': images that size and EXIF call one camera share intrinsics only "
        "when their starting focal lengths (their subsets' estimates) lie within this fraction "
        "of the smallest; beyond it they get separate sets (a zoom without a focal tag, a "
        "crop, or photos without EXIF that merely share a size)",
    )
    refine_focal: bool = Field(True, description="refine the focal length(s)")
    refine_principal_point: bool = Field(False, description="refine the principal point")
    refine_distortion: bool = Field(True, description="refine k1 (SIMPLE_RADIAL only)")
    confidence_weights: bool = Field(
        True, description="weight each track's residuals by its confidence C_l (else 1)"
    )
    intrinsics_mode: Literal["fixed", "prior"] = Field(
        "fixed",
        description="known intrinsics: 'fixed' (not refined) or 'prior' (start there, penalise "
        "the log-focal deviation with prior_weight; adam and lm)",
    )
    prior_weight: float = Field(
        1.0,
        gt=0.0,
        description="weight of the mean squared log-focal deviation from the known focal, "
        "against the confidence-weighted mean loss per observation",
    )
    log_every: int = Field(10, ge=1, description="adam: history row every this many steps")

    @property
    def max_iterations(self) -> int:
        """``iterations``, or the (resolved) solver's default when it is None."""
        if self.iterations is not None:
            return self.iterations
        if self.solver == "auto":
            raise ValueError("resolve solver 'auto' first (BAOptions.resolved)")
        return DEFAULT_ITERATIONS[self.solver]

    def resolved(self, observations: int) -> BAOptions:
        """These options with ``solver: auto`` decided for a problem of ``observations`` kept
        observations (see :data:`LM_MAX_OBSERVATIONS`)."""
        if self.solver != "auto":
            return self
        solver = "lm" if observations <= LM_MAX_OBSERVATIONS else "adam"
        return self.model_copy(update={"solver": solver})

    def check_known_intrinsics(self, given: bool) -> None:
        """ConfigError when known intrinsics come with a combination the solver cannot do."""
        if given and self.solver == "ceres" and self.intrinsics_mode == "prior":
            raise ConfigError(
                "intrinsics_mode 'prior' needs solver 'lm' or 'adam' (pycolmap's bundle adjustment "
                "has no focal prior); use intrinsics_mode 'fixed' with solver 'ceres'"
            )
