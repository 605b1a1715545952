"""What the neural backends (``vggt``, ``pi3``) share: finding and loading weights offline,
choosing the device and precision, building the model's image batch, and the backend skeleton
(:class:`NeuralBackend`: one model load per process, then per subset one forward pass).

Weights are never downloaded. They come from ``weights`` (a file: ``.safetensors`` preferred,
``.pt``/``.pth`` loaded with ``torch.load(weights_only=True)``, never an arbitrary pickle; or a
folder holding one) or, when ``weights`` is not set, from a Hugging Face hub repository that is
already in the local cache (``huggingface_hub.try_to_load_from_cache``). torch is imported
lazily, inside the functions.
"""

from __future__ import annotations

import importlib
import importlib.metadata
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from merg3r_flow.backends.base import SubsetInput, SubsetPrediction
from merg3r_flow.backends.convert import FrameLayout
from merg3r_flow.errors import ConfigError, InputError
from merg3r_flow.imageio import load_rgb

WEIGHT_FILE_NAMES: tuple[str, ...] = ("model.safetensors", "model.pt", "model.pth")
"""File names looked for in a weights folder and in a hub cache, in order of preference."""

Precision = Literal["auto", "float32", "bfloat16", "float16"]


def import_torch() -> Any:
    """The torch module, or a ConfigError with the install hint."""
    try:
        return importlib.import_module("torch")
    except ImportError as exc:
        raise ConfigError(
            "the neural geometry backends need PyTorch: pip install torch (see pytorch.org for "
            "the CUDA build matching your driver)"
        ) from exc


def import_optional(module: str, backend: str, install: str) -> Any:
    """Import ``module`` of an optional model package, or ConfigError naming how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ConfigError(
            f"geometry backend {backend!r} needs the package providing {module!r}, which is not "
            f"installed: pip install {install}"
        ) from exc


def package_version(distribution: str) -> str:
    """Installed version of ``distribution``, or "unknown"."""
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _file_in_folder(folder: Path) -> Path | None:
    for name in WEIGHT_FILE_NAMES:
        if (folder / name).is_file():
            return folder / name
    for pattern in ("*.safetensors", "*.pt", "*.pth"):
        found = sorted(folder.glob(pattern))
        if len(found) == 1:
            return found[0]
    return None


def resolve_weights(
    weights: Path | None,
    hub_repo: str,
    backend: str,
    how_to_get: str,
    cache_dir: Path | None = None,
) -> Path:
    """The weights file to load, never touching the network.

    Args:
        weights: a weights file or a folder holding one (``model.safetensors`` first), or None
            to use ``hub_repo`` from the Hugging Face cache.
        hub_repo: hub repository id (e.g. "facebook/VGGT-1B") looked up in the cache.
        backend: backend name, for messages.
        how_to_get: one sentence telling the user how to obtain the weights.
        cache_dir: Hugging Face cache folder (default: the library's, ``HF_HUB_CACHE``).

    Raises:
        InputError: the file or folder is missing or holds no weights, or the cache lacks them.
    """
    if weights is not None:
        path = Path(weights).expanduser()
        if path.is_file():
            if path.suffix.lower() not in (".safetensors", ".pt", ".pth"):
                raise InputError(
                    f"{backend} weights {path} must be a .safetensors (preferred), .pt or .pth file"
                )
            return path
        if path.is_dir():
            found = _file_in_folder(path)
            if found is None:
                raise InputError(
                    f"{backend} weights folder {path} holds no model.safetensors (or a single "
                    f".safetensors/.pt file); {how_to_get}"
                )
            return found
        raise InputError(f"{backend} weights {path} do not exist; {how_to_get}")
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError as exc:
        raise InputError(
            f"{backend}: no weights given and huggingface_hub is not installed to look in the "
            f"hub cache; set the backend option weights=PATH; {how_to_get}"
        ) from exc
    for name in WEIGHT_FILE_NAMES:
        hit = try_to_load_from_cache(
            hub_repo, name, cache_dir=None if cache_dir is None else str(cache_dir)
        )
        if isinstance(hit, str) and Path(hit).is_file():
            return Path(hit)
    raise InputError(
        f"{backend}: no weights given (option weights) and {hub_repo!r} is not in the Hugging "
        f"Face cache; {how_to_get}"
    )


def load_state_dict(path: Path, backend: str) -> dict[str, Any]:
    """Tensors of a weights file: safetensors, or a torch file read with ``weights_only=True``
    (a plain state dict, or one under a "model" or "state_dict" key)."""
    torch = import_torch()
    try:
        if path.suffix.lower() == ".safetensors":
            from safetensors.torch import load_file

            return dict(load_file(str(path), device="cpu"))
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:
        raise InputError(f"{backend} weights {path} cannot be read: {exc}") from exc
    if isinstance(obj, dict):
        for key in ("model", "state_dict"):
            if isinstance(obj.get(key), dict):
                obj = obj[key]
                break
    if not isinstance(obj, dict) or not all(torch.is_tensor(v) for v in obj.values()):
        raise InputError(f"{backend} weights {path} are not a state dict of tensors")
    return obj


def apply_state_dict(
    model: Any,
    state: dict[str, Any],
    path: Path,
    backend: str,
    unexpected_modules: Sequence[str] = (),
) -> None:
    """Load ``state`` into ``model``; every parameter must be present, and a key the model
    does not have is refused unless it is one of ``unexpected_modules`` or lies under one
    (top-level modules or parameters of the released checkpoint that the model is built
    without, e.g. ``"track_head"``).

    Raises:
        InputError: a shape mismatch, a missing key, or an unexpected key outside those modules.
    """
    try:
        result = model.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # shape mismatches are raised even when not strict
        raise InputError(
            f"{backend} weights {path} do not match the model ({str(exc).splitlines()[-1]}); "
            "use the official checkpoint of this model variant"
        ) from exc
    missing = list(result.missing_keys)
    skipped = tuple(unexpected_modules)
    unexpected = [
        k for k in result.unexpected_keys
        if k not in skipped and not k.startswith(tuple(m + "." for m in skipped))
    ]  # fmt: skip
    if missing or unexpected:
        raise InputError(
            f"{backend} weights {path} do not match the model: {len(missing)} missing keys "
            f"{missing[:3]}, {len(unexpected)} unexpected keys {unexpected[:3]}; use the "
            "official checkpoint of this model variant"
        )


def resolve_device(device: str | None) -> str:
    """ "cuda" when available for None/"auto", else the validated device string."""
    torch = import_torch()
    if device in (None, "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device={device!r} requested but CUDA is not available; use 'cpu'")
    if device != "cpu" and not device.startswith(("cuda", "mps")):
        raise ConfigError(f"unknown device {device!r}: use 'cpu', 'cuda', 'cuda:N' or 'mps'")
    return device


BF16_MIN_CAPABILITY = (8, 0)
"""CUDA compute capability from which ``precision: auto`` uses bfloat16 (Ampere and newer);
older GPUs (V100 7.0, T4 7.5) emulate it slowly, so they get float16."""


def cuda_capability(device: str) -> tuple[int, int]:
    """(major, minor) compute capability of the CUDA device ``device`` ("cuda" is the current
    one, "cuda:N" device N), asked of that device, not of the current one."""
    torch = import_torch()
    return tuple(torch.cuda.get_device_capability(torch.device(device)))  # type: ignore[return-value]


def autocast_dtype(device: str, precision: Precision) -> Any:
    """The autocast dtype for ``device`` (None: plain float32). "auto" is bfloat16 on a CUDA
    device of compute capability >= 8.0 (:data:`BF16_MIN_CAPABILITY`), float16 on older CUDA
    devices, and float32 elsewhere (CPU, MPS)."""
    torch = import_torch()
    if precision == "float32":
        return None
    if not device.startswith("cuda"):
        if precision == "auto":
            return None
        raise ConfigError(f"precision={precision!r} needs a CUDA device; use 'float32' or 'auto'")
    if precision == "bfloat16":
        return torch.bfloat16
    if precision == "auto" and cuda_capability(device) >= BF16_MIN_CAPABILITY:
        return torch.bfloat16
    return torch.float16


_WEIGHT_HASHES: dict[tuple[str, int, int], str] = {}


def weights_hash(path: Path) -> str:
    """Content hash of a weights file, computed once per process for a given file (cached by
    resolved path, size and modification time: a replaced file is hashed again)."""
    from merg3r_flow.hashing import hash_file

    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _WEIGHT_HASHES:
        _WEIGHT_HASHES[key] = hash_file(path)
    return _WEIGHT_HASHES[key]


@dataclass(frozen=True)
class LoadedFrame:
    """One preprocessed frame: ``image`` float32 [h, w, 3] in [0, 1] on the layout's canvas."""

    image: np.ndarray
    layout: FrameLayout


def place_on_canvas(resized: np.ndarray, layout: FrameLayout, fill: float) -> np.ndarray:
    """float32 [H, W, 3] canvas of ``layout.canvas_size`` holding ``resized`` [h, w, 3] (values
    in [0, 1]) at ``layout.offset`` (cropped where it overhangs), ``fill`` elsewhere."""
    cw, ch = layout.canvas_size
    ox, oy = layout.offset
    canvas = np.full((ch, cw, 3), fill, np.float32)
    h, w = resized.shape[:2]
    x0, y0 = max(0, ox), max(0, oy)
    x1, y1 = min(cw, ox + w), min(ch, oy + h)
    if x1 > x0 and y1 > y0:
        canvas[y0:y1, x0:x1] = resized[y0 - oy : y1 - oy, x0 - ox : x1 - ox]
    return canvas


def check_sizes(subset: SubsetInput, index: int, image: np.ndarray) -> None:
    """InputError when a loaded image's size differs from the catalogue's (the file changed)."""
    w, h = (int(s) for s in subset.sizes[index])
    if image.shape[:2] != (h, w):
        raise InputError(
            f"image {subset.paths[index]} is {image.shape[1]}x{image.shape[0]} but the "
            f"catalogue says {w}x{h}; the file changed since `merg3r catalog`: rerun it"
        )


def load_frames(
    subset: SubsetInput,
    layouts: Sequence[FrameLayout],
    resample: Literal["bicubic", "lanczos"],
    fill: float = 1.0,
) -> np.ndarray:
    """float32 [T, 3, H, W] batch in [0, 1]: each image loaded (EXIF-oriented RGB), resized
    with PIL (``resample``) to its layout's ``resized_size`` and placed on the canvas."""
    from PIL import Image

    method = Image.Resampling.BICUBIC if resample == "bicubic" else Image.Resampling.LANCZOS
    out: list[np.ndarray] = []
    for i, layout in enumerate(layouts):
        rgb = load_rgb(subset.paths[i])
        check_sizes(subset, i, rgb)
        if (rgb.shape[1], rgb.shape[0]) != layout.resized_size:
            rgb = np.asarray(Image.fromarray(rgb).resize(layout.resized_size, method))
        image = place_on_canvas(rgb.astype(np.float32) / 255.0, layout, fill)
        out.append(image.transpose(2, 0, 1))
    return np.stack(out)


def run_model(
    model: Any,
    images: np.ndarray,
    device: str,
    precision: Precision,
    keep: Sequence[str] | None = None,
) -> dict:
    """Call ``model`` on the batch [1, T, 3, H, W] without gradients (autocast per
    :func:`autocast_dtype`); returns the outputs named in ``keep`` (all when None), every tensor
    as float32 numpy. Outputs not kept never leave the device."""
    torch = import_torch()
    x = torch.from_numpy(np.ascontiguousarray(images))[None].to(device)
    dtype = autocast_dtype(device, precision)
    with torch.inference_mode():
        if dtype is None:
            raw = model(x)
        else:
            with torch.autocast(device_type="cuda", dtype=dtype):
                raw = model(x)
    if not isinstance(raw, dict):
        raise TypeError(f"the model returned {type(raw).__name__}, expected a dict of tensors")
    wanted = raw.keys() if keep is None else [k for k in keep if k in raw]
    out = {k: raw[k].detach().float().cpu().numpy() if torch.is_tensor(raw[k]) else raw[k]
           for k in wanted}  # fmt: skip
    del raw, x
    return out


class NeuralBackend:
    """The skeleton of a feed-forward geometry backend (``vggt``, ``pi3``): one model load per
    process, then per subset: layouts, image batch, one forward pass, conversion.

    A subclass sets ``name`` (the backend), ``package`` (the distribution whose version is
    recorded), ``resample`` and ``fill`` (how frames are resized and padded), and implements
    :meth:`layouts` (each frame's preprocessing geometry), :meth:`build_model` (the official
    network, before its weights), :meth:`convert_outputs` (the contract prediction from the
    network's outputs) and, where they differ from the defaults, :attr:`hub_repo`,
    :meth:`how_to_get` and ``unexpected_weight_modules``.

    Args:
        options: the backend's options (``weights``, ``cache_dir``, ``precision`` at least).
        model: an already built model to use instead of the official package and weights (for
            tests and callers holding a model).
    """

    name: str = ""
    package: str = ""
    resample: Literal["bicubic", "lanczos"] = "bicubic"
    fill: float = 1.0
    #: modules of the released checkpoint that the network is built without (a branch the
    #: contract does not use): their tensors are skipped, any other unknown key is refused
    unexpected_weight_modules: tuple[str, ...] = ()
    #: the network outputs :meth:`convert_outputs` reads; the others stay on the device
    output_keys: tuple[str, ...] = ()
    #: kept by :func:`merg3r_flow.backends.registry.shared_backend` across the subsets of a
    #: worker process, so that the model is loaded once per worker
    keep_loaded: bool = True

    def __init__(self, options: Any, model: Any | None = None) -> None:
        self.options = options
        self._model = model
        self._device: str | None = None
        self._injected = model is not None
        self._weights_path: Path | None = None
        self._weights_hash = ""

    @property
    def hub_repo(self) -> str:
        """The Hugging Face repository looked up in the local cache when ``weights`` is None."""
        return str(self.options.hub_repo)

    def how_to_get(self) -> str:
        """How a user gets the weights, for the error when they are missing."""
        repo = self.hub_repo
        return (
            f"run `hf download {repo} model.safetensors` on a machine with network (fills the "
            f"Hugging Face cache) or download https://huggingface.co/{repo}/resolve/main/"
            "model.safetensors and set weights=PATH"
        )

    def build_model(self) -> Any:
        """The official network without its weights (imports the optional package)."""
        raise NotImplementedError

    def layouts(self, subset: SubsetInput) -> list[FrameLayout]:
        """Each frame's preprocessing geometry."""
        raise NotImplementedError

    def convert_outputs(
        self, out: dict[str, Any], layouts: list[FrameLayout], version: str
    ) -> SubsetPrediction:
        """The contract prediction from the network's outputs (numpy, batch axis first)."""
        raise NotImplementedError

    def load_model(self, device: str) -> Any:
        """The model on ``device``: the injected one, or the official one with its weights
        (loaded once per process, moved only when the device changes). Says on stderr when
        it loads weights, with the time taken."""
        import sys
        import time

        if self._model is None:
            o = self.options
            path = resolve_weights(o.weights, self.hub_repo, self.name, self.how_to_get(),
                                   o.cache_dir)  # fmt: skip
            import_torch()
            start = time.monotonic()
            model = self.build_model()
            apply_state_dict(
                model, load_state_dict(path, self.name), path, self.name,
                unexpected_modules=self.unexpected_weight_modules,
            )  # fmt: skip
            self._model = model.eval()
            self._weights_path = path
            self._weights_hash = weights_hash(path)
            print(
                f"  {self.name}: loaded weights {path} ({path.stat().st_size / 2**20:.0f} MiB) "
                f"in {time.monotonic() - start:.1f} s",
                file=sys.stderr, flush=True,
            )  # fmt: skip
        if self._device != device and hasattr(self._model, "to"):
            self._model = self._model.to(device)
        self._device = device
        return self._model

    def predict(self, subset: SubsetInput, device: str | None = None) -> SubsetPrediction:
        """Reconstruct one subset: layouts, the image batch, one forward pass, conversion."""
        from merg3r_flow.backends.base import empty_prediction

        version = package_version(self.package) if not self._injected else "injected"
        if len(subset) == 0:
            return empty_prediction(0, 0, 0, self.name, version)
        dev = resolve_device(device)
        layouts = self.layouts(subset)
        model = self.load_model(dev)
        images = load_frames(subset, layouts, self.resample, fill=self.fill)
        out = run_model(model, images, dev, self.options.precision, self.output_keys or None)
        return self.convert_outputs(out, layouts, version)

    def run_info(self, canvas: tuple[int, int], **extra: float | int | str) -> dict:
        """``SubsetPrediction.info``: the model input size, ``extra``, the weights file and the
        device."""
        info: dict[str, float | int | str] = {
            "image_width": canvas[0], "image_height": canvas[1], **extra,
        }  # fmt: skip
        if self._weights_path is not None:
            info["weights"] = str(self._weights_path)
        if self._device is not None:
            info["device"] = self._device
        return info
