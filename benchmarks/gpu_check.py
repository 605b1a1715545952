"""GPU check: the real VGGT / Pi3 networks (random weights) through ``infer-subset`` at T = 50,
100 and 200 frames, peak GPU memory and seconds per subset, and the largest whole-scene T that
still fits on the device. Nothing is fetched from the network.

For each backend whose official package imports (``--sources DIR`` puts local checkouts
``DIR/vggt`` and ``DIR/Pi3`` on the path first), the script builds the upstream network with
random weights (``torch.manual_seed(0)``; the networks have one size: VGGT-1B, Pi3X without its
multimodal branch), saves them as safetensors, and then for each T:

1. a workspace whose images are the first T frames of one synthetic orbit (``merg3r synth``,
   rendered once at ``--width x --height``), ``embed --descriptor tiny``, ``order``, and
   ``partition --subset-size T`` (one subset: whole-scene inference);
2. ``merg3r infer-subset`` with the backend on the random weights (in this process, so the model
   loads once for all T: load time reported apart), timed, with the device's peak memory
   (``torch.cuda.max_memory_allocated``, reset before; the process peak RSS on a CPU).

Then, with ``--probe``, T grows by ``--probe-factor`` from the largest size (the frames repeat
cyclically; only memory is measured) until the forward pass runs out of memory, a run takes
longer than the time left, or ``--probe-max`` is reached: the largest T that fitted is
recorded. Every finished row prints at once and the JSON (``--out``) is rewritten after each,
so a run stopped by its time budget (``--budget-s``, default 420 s of the 8-minute slot) keeps
what it measured.

On the GPU machine (no registry there; torch, PIL, pyarrow, scipy, typer, rich, safetensors are
in its image; carry the rest as wheels, and the upstream sources as files)::

    # here, once: wheels for the device's Python 3.12 and the upstream checkouts
    pip download --only-binary=:all: --python-version 3.12 --platform manylinux2014_x86_64 \\
        -d .device/wheels pydantic zarr pycolmap numcodecs
    cp -r /path/to/Pi3 /path/to/vggt .device/src/        # .device/ is git-ignored
    # there (device run, carry [".device"]):
    pip install --no-index --find-links .device/wheels --no-deps pydantic pydantic-core \\
        zarr numcodecs pycolmap ... && pip install --no-deps -e . && \\
        python benchmarks/gpu_check.py --sources .device/src --out $OUT/gpu_check.json --probe

On a CPU at tiny size (what the tests run): ``--device cpu --sizes 2 3 --pixel-limit 4704
--width 64 --height 48``.

Usage: ``python benchmarks/gpu_check.py [--backends vggt pi3] [--sizes 50 100 200]
[--device cuda] [--probe] [--out FILE] [--work DIR] [--budget-s 420]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results" / "gpu_check.json"
MIB = 2**20
UPSTREAM = {"vggt": ("vggt", "vggt.models.vggt"), "pi3": ("Pi3", "pi3.models.pi3x")}
"""backend -> (checkout folder under --sources, module holding the network)."""


def build_network(backend: str) -> Any:
    """The upstream network with random weights, as the adapter builds it."""
    import torch

    from merg3r_flow.backends.registry import create_backend

    torch.manual_seed(0)
    return create_backend(backend, {}).build_model()  # type: ignore[attr-defined]


def available(backend: str) -> str | None:
    """None when the backend's package imports, else why not."""
    import importlib

    try:
        importlib.import_module(UPSTREAM[backend][1])
    except ImportError as exc:
        return f"{UPSTREAM[backend][1]} does not import: {exc}"
    return None


def render_scene(root: Path, frames: int, width: int, height: int) -> Path:
    """One synthetic orbit of ``frames`` views; returns its images folder."""
    from merg3r_flow.synth import SynthOptions, generate

    images = root / "scene" / "images"
    if not images.is_dir():
        generate(
            SynthOptions(scene="room", trajectory="orbit", num_frames=max(10, frames),
                         width=width, height=height, seed=0),
            root / "scene",
        )  # fmt: skip
    return images


def cli(*argv: object) -> int:
    from merg3r_flow.cli.app import build_app, run_cli

    return run_cli(build_app(), [str(a) for a in argv])


class Peak:
    """Peak memory of what runs inside the block: the device's allocator on CUDA, else the
    process's maximum RSS (which never decreases: rows after a larger one repeat its peak)."""

    def __init__(self, device: str) -> None:
        self.device, self.mib = device, 0.0

    def __enter__(self) -> Peak:
        if self.device.startswith("cuda"):
            import torch

            torch.cuda.synchronize(self.device)
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats(self.device)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.device.startswith("cuda"):
            import torch

            torch.cuda.synchronize(self.device)
            self.mib = torch.cuda.max_memory_allocated(self.device) / MIB
        else:
            self.mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def is_oom(exc: BaseException) -> bool:
    import torch

    return isinstance(exc, torch.cuda.OutOfMemoryError) or "out of memory" in str(exc).lower()


def run_size(
    backend: str, t: int, images: Path, work: Path, options: dict, device: str
) -> dict[str, Any]:
    """infer-subset of one whole-scene subset of the first ``t`` frames."""
    folder = work / f"{backend}_T{t}"
    shutil.rmtree(folder, ignore_errors=True)
    (folder / "images").mkdir(parents=True)
    for src in sorted(images.iterdir())[:t]:  # hard links (embed refuses links that leave)
        try:
            os.link(src, folder / "images" / src.name)
        except OSError:
            shutil.copy2(src, folder / "images" / src.name)
    w = folder / "w"
    for argv in (
        ("embed", w, "--images", folder / "images", "--descriptor", "tiny", "--device", "cpu"),
        ("order", w),
        ("partition", w, "--subset-size", t, "--overlap", 1),
    ):
        if cli(*argv) != 0:
            raise RuntimeError(f"merg3r {argv[0]} failed for T = {t}")
    (w / "merg3r.yaml").write_text(
        json.dumps({"infer-subset": {"backend": backend, "backend_options": options}})
    )
    start = time.monotonic()
    with Peak(device) as peak:
        code = cli("infer-subset", w, "--device", device)
    seconds = time.monotonic() - start
    row: dict[str, Any] = {"backend": backend, "T": t, "ok": code == 0, "seconds": seconds,
                           "peak_mib": round(peak.mib, 1)}  # fmt: skip
    if code == 0:
        from merg3r_flow.schemas.artifacts import SubsetPredictionGroup
        from merg3r_flow.store import open_zarr

        group, attrs = open_zarr(
            w / "infer-subset" / "subset_0000" / "prediction.zarr", SubsetPredictionGroup
        )
        row.update(
            frames=int(group["image_ids"].shape[0]),
            registered=int(group["registered"][:].sum()),
            input_size=[attrs.info.get("image_width"), attrs.info.get("image_height")],
        )
    shutil.rmtree(folder, ignore_errors=True)
    return row


def probe(backend_obj: Any, images: Path, t: int, device: str) -> tuple[bool, float, float, str]:
    """One forward pass over ``t`` frames (cycled): (fitted, seconds, peak MiB, error)."""
    import numpy as np
    from PIL import Image

    from merg3r_flow.backends.base import SubsetInput

    files = sorted(images.iterdir())
    paths = tuple(files[i % len(files)] for i in range(t))
    size = Image.open(paths[0]).size
    subset = SubsetInput(
        subset_id=0, image_ids=np.arange(t), paths=paths, sizes=np.array([size] * t),
        names=tuple(f"{i:06d}.png" for i in range(t)), dataset_root=images,
    )  # fmt: skip
    start = time.monotonic()
    try:
        with Peak(device) as peak:
            backend_obj.predict(subset, device=device)
    except Exception as exc:  # an out-of-memory error ends the probe; others are reported
        if device.startswith("cuda"):
            import torch

            torch.cuda.empty_cache()
        if is_oom(exc):
            return False, time.monotonic() - start, 0.0, "out of memory"
        raise
    return True, time.monotonic() - start, peak.mib, ""


def device_info(device: str) -> dict[str, Any]:
    import torch

    info: dict[str, Any] = {
        "device": device, "torch": torch.__version__, "python": platform.python_version(),
        "host": platform.node(),
    }  # fmt: skip
    if device.startswith("cuda"):
        from merg3r_flow.backends.neural_common import autocast_dtype, cuda_capability

        info.update(name=torch.cuda.get_device_name(device),
                    capability=list(cuda_capability(device)),
                    total_mib=torch.cuda.get_device_properties(device).total_memory / MIB,
                    autocast=str(autocast_dtype(device, "auto")))  # fmt: skip
    return info


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backends", nargs="+", default=["vggt", "pi3"], choices=list(UPSTREAM))
    parser.add_argument("--sizes", nargs="+", type=int, default=[50, 100, 200])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--sources", type=Path, help="folder of upstream checkouts (vggt/, Pi3/)")
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--pixel-limit", type=int, help="pi3 pixel_limit (default: Pi3's own)")
    parser.add_argument("--image-size", type=int, help="vggt image_size (default: 518)")
    parser.add_argument("--probe", action="store_true", help="find the largest T that fits")
    parser.add_argument("--probe-factor", type=float, default=1.5)
    parser.add_argument("--probe-max", type=int, default=2000)
    parser.add_argument("--budget-s", type=float, default=420.0)
    parser.add_argument("--work", type=Path, help="scratch folder (default: a temporary one)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    started = time.monotonic()
    if args.sources is not None:
        for backend in args.backends:
            checkout = args.sources / UPSTREAM[backend][0]
            if checkout.is_dir():
                sys.path.insert(0, str(checkout.resolve()))
    import torch

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print(f"error: --device {args.device} but torch sees no CUDA device", file=sys.stderr)
        return 2
    work = args.work or Path(tempfile.mkdtemp(prefix="gpu_check_"))
    work.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"machine": device_info(args.device), "sizes": args.sizes,
                              "budget_s": args.budget_s, "backends": {}}  # fmt: skip

    def save() -> None:
        result["wall_s"] = round(time.monotonic() - started, 1)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(".tmp")
        tmp.write_text(json.dumps(result, indent=2))
        tmp.replace(args.out)

    def left() -> float:
        return args.budget_s - (time.monotonic() - started)

    images = render_scene(work, max(args.sizes), args.width, args.height)
    print(f"{'backend':8} {'T':>5} {'s/subset':>9} {'peak MiB':>9} {'registered':>10}", flush=True)
    for backend in args.backends:
        entry: dict[str, Any] = {"rows": []}
        result["backends"][backend] = entry
        why = available(backend)
        if why is not None:
            entry["skipped"] = why
            print(f"{backend:8} skipped: {why}", flush=True)
            save()
            continue
        from safetensors.torch import save_file

        from merg3r_flow.backends.registry import shared_backend

        t0 = time.monotonic()
        net = build_network(backend)
        weights = work / f"{backend}_random.safetensors"
        save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(weights))
        entry["parameters"] = int(sum(p.numel() for p in net.parameters()))
        del net
        options: dict[str, Any] = {"weights": str(weights)}
        if backend == "pi3" and args.pixel_limit:
            options["pixel_limit"] = args.pixel_limit
        if backend == "vggt" and args.image_size:
            options["image_size"] = args.image_size
        shared = shared_backend(backend, options)
        shared.load_model(args.device)  # type: ignore[attr-defined]
        entry["build_and_load_s"] = round(time.monotonic() - t0, 1)
        save()
        for t in args.sizes:
            if left() <= 0:
                entry["stopped"] = f"time budget spent before T = {t}"
                break
            row = run_size(backend, t, images, work, options, args.device)
            entry["rows"].append(row)
            print(f"{backend:8} {t:5d} {row['seconds']:9.2f} {row['peak_mib']:9.0f} "
                  f"{row.get('registered', '-')!s:>10}{'' if row['ok'] else '  FAILED'}",
                  flush=True)  # fmt: skip
            save()
        if args.probe and "stopped" not in entry:
            fitted = max((r["T"] for r in entry["rows"] if r["ok"]), default=0)
            t = max(args.sizes)
            probes: list[dict[str, Any]] = []
            entry["probe"] = probes
            while True:
                t = min(args.probe_max, max(t + 1, round(t * args.probe_factor)))
                last = probes[-1]["seconds"] if probes else entry["rows"][-1]["seconds"]
                if left() < 2.5 * last:
                    entry["probe_stopped"] = f"time budget: T = {t} would not finish"
                    break
                ok, seconds, mib, error = probe(shared, images, t, args.device)
                probes.append({"T": t, "fits": ok, "seconds": round(seconds, 2),
                               "peak_mib": round(mib, 1), "error": error})  # fmt: skip
                note = "probe" if ok else error
                print(f"{backend:8} {t:5d} {seconds:9.2f} {mib:9.0f} {note:>10}", flush=True)
                if ok:
                    fitted = t
                save()
                if not ok or t >= args.probe_max:
                    break
            entry["largest_T_that_fits"] = fitted
            save()
        from merg3r_flow.backends.registry import release_shared

        release_shared(backend)  # free the device for the next backend
        if args.device.startswith("cuda"):
            torch.cuda.empty_cache()
    save()
    print(f"wrote {args.out} ({time.monotonic() - started:.0f} s)", flush=True)
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
