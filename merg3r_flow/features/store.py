"""The one on-disk store of local features: ``embed/features.zarr`` (:class:`FeaturesGroup`).

``embed`` extracts every usable image's features once (:func:`write_features`); the colmap
backend of ``infer-subset`` imports them into its COLMAP database, ``match`` matches them,
``track`` and ``export`` read keypoints by id (:class:`FeatureStore`). Keypoints are in pixels
of the ORIGINAL image with OpenCV centres (the centre of the top-left pixel is (0, 0)).
"""

from __future__ import annotations

import contextlib
import os
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import numpy as np

from merg3r_flow.features.base import FeatureOptions, Features

if TYPE_CHECKING:
    from concurrent.futures import Future

V = TypeVar("V")


class LRU(Generic[V]):
    """A tiny least-recently-used cache of ``load(key)`` results."""

    def __init__(self, load: Callable[[int], V], size: int) -> None:
        self._load, self._size = load, size
        self._items: OrderedDict[int, V] = OrderedDict()

    def __getitem__(self, key: int) -> V:
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        value = self._load(key)
        self._items[key] = value
        if len(self._items) > self._size:
            self._items.popitem(last=False)
        return value


def features_path(embed_dir: Path) -> Path:
    """Where ``embed`` wrote the local features (its artifact ``features``)."""
    from merg3r_flow.artifacts import artifact_path

    return artifact_path(embed_dir, "embed", "features")


#: in a worker process of :class:`ExtractorPool`: its extractor and image loader
_worker: dict[str, Any] = {}


def _init_worker(options: FeatureOptions, load: Callable[[Path], np.ndarray], parent: int) -> None:
    import signal

    from merg3r_flow.features.registry import make_extractor
    from merg3r_flow.workers import exit_with_parent

    _worker["extractor"], _worker["load"] = make_extractor(options), load
    # after the extractor: importing pycolmap installs glog's own SIGTERM handler (a C stack
    # dump). Ctrl-C reaches the whole process group, SLURM's SIGTERM every process of the job:
    # the parent handles both (it stops the pool and says where the run stopped); a worker
    # finishes its one image and exits with the pool, or when the parent is gone
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    exit_with_parent(parent)


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM blocked in this thread for the block: a process started meanwhile
    inherits the mask (through fork and exec), so a Ctrl-C or SIGTERM that reaches it while it
    imports stays pending until its initializer ignores it (which discards it); one that
    reaches this process is handled when the block ends, or at once by another thread's
    delivery, never lost. (Ignoring them here instead, so that the children inherit the
    ignoring, lost a signal that arrived during the block: the run went on to exit 0.)

    Another thread's delivery runs the Python handler in this thread at once, even while the
    mask blocks it here: a KeyboardInterrupt in the middle of starting a worker closed its pipe
    before the worker had read its start-up data, and the worker printed a traceback
    (EOFError). So for the block the handlers only record the signal, and the first one
    recorded is raised again once the block ends."""
    import signal
    import threading

    held = (signal.SIGINT, signal.SIGTERM)
    caught: list[int] = []
    main = threading.current_thread() is threading.main_thread()
    previous = {s: signal.getsignal(s) for s in held} if main else {}
    for s in previous:
        signal.signal(s, lambda signum, _frame: caught.append(signum))
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, set(held))
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        for s, handler in previous.items():
            signal.signal(s, handler)
        if caught:
            signal.raise_signal(caught[0])


def _extract_one(path: Path) -> Features:
    return _worker["extractor"].extract(_worker["load"](path))


def _ready() -> None:
    """A task that returns once its worker has started (imports, extractor built)."""


class ExtractorPool:
    """``workers`` spawned processes that extract features with ``options``, started at
    construction (each imports and builds its extractor once) so that they get ready while the
    caller does other work; :meth:`extract` then uses them. ``load`` must be
    picklable (a module-level function)."""

    def __init__(
        self, options: FeatureOptions, workers: int, load: Callable[[Path], np.ndarray]
    ) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self.options, self.workers, self.load = options, workers, load
        self.executor = ProcessPoolExecutor(
            workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(options, load, os.getpid()),
        )
        # the pool starts a process on each of the first submits: they start with SIGINT and
        # SIGTERM blocked (the mask is inherited through exec), so a Ctrl-C while a worker is
        # still importing prints nothing there; the parent handles one as soon as they exist.
        # They need nothing of the main module (the merg3r CLI): it is not run in them again
        from merg3r_flow.workers import main_module_hidden

        with _signals_held(), main_module_hidden():
            for _ in range(workers):
                self.executor.submit(_ready)

    def close(self, wait: bool) -> None:
        """Stop the workers (``wait``: after the images in flight; else cancel them)."""
        self.executor.shutdown(wait=wait, cancel_futures=True)

    def extract(self, paths: Sequence[Path]) -> Iterator[Features]:
        """Each image's features, in ``paths`` order; at most two images per worker are in
        flight, so memory stays bounded whatever N. An error in a worker is raised here, for
        the image it happened on (the pool is then stopped without waiting)."""
        pending: deque[Future[Features]] = deque()
        try:
            for path in paths:
                pending.append(self.executor.submit(_extract_one, path))
                if len(pending) >= 2 * self.workers:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            if pending:
                self.close(wait=False)


@contextlib.contextmanager
def extractor_pool(
    options: FeatureOptions, workers: int, load: Callable[[Path], np.ndarray] | None = None
) -> Iterator[ExtractorPool | None]:
    """An :class:`ExtractorPool` for the block, or None where processes would not help (one
    worker, or an extractor without ``parallel_processes``: the learned ones run batched)."""
    from merg3r_flow.features.registry import EXTRACTORS, make_extractor
    from merg3r_flow.imageio import load_rgb

    cls = EXTRACTORS.get(options.name)
    if workers <= 1 or not getattr(cls, "parallel_processes", False):
        yield None
        return
    # this process builds its extractor first, as write_features would: importing pycolmap
    # here, before any worker exists, keeps the moment when glog's own SIGTERM handler is
    # installed (until the CLI's replaces it) out of the time a Ctrl-C or SIGTERM to the
    # whole group can come while the workers start
    make_extractor(options)
    pool = ExtractorPool(options, workers, load or load_rgb)
    failed = True
    try:
        yield pool
        failed = False
    finally:
        pool.close(wait=not failed)


def write_features(
    path: Path,
    items: Sequence[tuple[int, Path]],
    options: FeatureOptions,
    progress: Callable[[int, int], None] | None = None,
    load: Callable[[Path], np.ndarray] | None = None,
    workers: int = 1,
    pool: ExtractorPool | None = None,
) -> tuple[int, str]:
    """Extract each image's features and append them to one ragged Zarr group at ``path``.

    Memory holds one image per worker and at most about 65,536 buffered keypoints, whatever N.

    Args:
        path: the ``features.zarr`` to write (atomically: nothing is left on failure).
        items: (image_id, file) per image, in the row order of the store.
        options: extractor and its options (``device`` already resolved).
        progress: called as ``progress(done, total)`` after each image.
        load: image file -> RGB uint8 [H, W, 3] (default: EXIF-oriented, alpha composited);
            with ``workers`` > 1 it must be picklable.
        workers: processes extracting at once, for an extractor that gains from them
            (``parallel_processes``: SIFT, one thread per image); the features are the same
            whatever the count. This process only waits meanwhile: its extracting too was
            tried and starved the spawned ones (COLMAP's SIFT holds the GIL, so the pool's
            threads could neither feed a worker nor take its result; fountain_p11's embed
            went from 17 to 24 s).
        pool: workers started earlier by :func:`extractor_pool` (with these ``options`` and
            ``load``), used instead of starting ``workers`` processes here.

    Returns:
        (total keypoints, device the extractor ran on).
    """
    from merg3r_flow.features.registry import make_extractor
    from merg3r_flow.imageio import load_rgb
    from merg3r_flow.schemas.matching import FeaturesGroup
    from merg3r_flow.store import zarr_writer

    load = load or (pool.load if pool is not None else load_rgb)
    extractor = make_extractor(options)
    dim = int(extractor.descriptor_dim)
    attrs = FeaturesGroup(
        extractor=options.name,
        extractor_options=options.model_dump(mode="json"),
        descriptor_dim=dim,
        max_keypoints=options.max_keypoints,
        resize_max_side=options.resize_max_side,
    )
    n = len(items)
    chunk = 65536
    offsets = np.zeros(n + 1, np.int64)
    sizes = np.zeros((n, 2), np.int64)
    with contextlib.ExitStack() as stack, zarr_writer(path, FeaturesGroup, attrs) as group:
        kp = group.create_array("keypoints", shape=(0, 2), dtype="float32", chunks=(chunk, 2))
        desc = group.create_array(
            "descriptors", shape=(0, dim), dtype="float16", chunks=(max(1024, chunk // dim), dim)
        )
        sc = group.create_array("scores", shape=(0,), dtype="float32", chunks=(chunk,))
        buffers: list[Features] = []

        def flush() -> None:
            if buffers:
                kp.append(np.concatenate([f.keypoints for f in buffers]))
                desc.append(np.concatenate([f.descriptors for f in buffers]).astype(np.float16))
                sc.append(np.concatenate([f.scores for f in buffers]))
                buffers.clear()

        if pool is None and len(items) > 1:
            pool = stack.enter_context(extractor_pool(options, min(workers, len(items)), load))
        if pool is not None and len(items) > 1:
            extracted: Iterator[Features] = pool.extract([p for _, p in items])
        else:
            extracted = (extractor.extract(load(p)) for _, p in items)
        for i, feats in enumerate(extracted):
            offsets[i + 1] = offsets[i] + len(feats)
            sizes[i] = feats.image_size
            buffers.append(feats)
            if sum(len(f) for f in buffers) >= chunk:
                flush()
            if progress is not None:
                progress(i + 1, n)
        flush()
        group.create_array("image_ids", data=np.asarray([i for i, _ in items], np.int64))
        group.create_array("offsets", data=offsets)
        group.create_array("sizes", data=sizes)
    return int(offsets[-1]), str(getattr(extractor, "device", "cpu"))


#: a store whose arrays take at most this many bytes on disk is read whole when opened (one
#: read per array: about 0.1 s for 16 images, against 20 ms per image read image by image)
PRELOAD_MAX_BYTES = 64 << 20


class FeatureStore:
    """Reads one image's :class:`~merg3r_flow.features.Features` from ``features.zarr``
    through an LRU cache of ``cache`` images; a small store (at most ``preload_max_bytes`` of
    keypoints, descriptors and scores) is read whole on opening instead."""

    def __init__(
        self, path: Path, cache: int = 64, preload_max_bytes: int = PRELOAD_MAX_BYTES
    ) -> None:
        from merg3r_flow.schemas.matching import FeaturesGroup
        from merg3r_flow.store import open_zarr

        self.path = Path(path)
        self.group, self.attrs = open_zarr(path, FeaturesGroup)
        self.image_ids = np.asarray(self.group["image_ids"][:], np.int64)
        self.offsets = np.asarray(self.group["offsets"][:], np.int64)
        self.sizes = np.asarray(self.group["sizes"][:], np.int64)
        self.row = {int(i): n for n, i in enumerate(self.image_ids)}
        self._cache: LRU[Any] = LRU(self._load, cache)
        names = ("keypoints", "descriptors", "scores")
        arrays = {name: self.group[name] for name in names}
        size = sum(int(np.prod(a.shape)) * a.dtype.itemsize for a in arrays.values())
        self._whole: dict[str, np.ndarray] | None = (
            {name: a[:] for name, a in arrays.items()} if size <= preload_max_bytes else None
        )

    def __contains__(self, image_id: int) -> bool:
        return int(image_id) in self.row

    def _rows(self, name: str, image_id: int) -> Any:
        n = self.row[int(image_id)]
        a, b = int(self.offsets[n]), int(self.offsets[n + 1])
        if self._whole is None:
            return self.group[name][a:b]
        return self._whole[name][a:b].copy()  # the caller's own, as a zarr read is

    def _load(self, image_id: int) -> Features:
        w, h = (int(v) for v in self.sizes[self.row[image_id]])
        return Features(
            np.asarray(self._rows("keypoints", image_id), np.float32),
            np.asarray(self._rows("descriptors", image_id), np.float32),
            np.asarray(self._rows("scores", image_id), np.float32),
            (w, h),
        )

    def features(self, image_id: int) -> Features:
        """All features of an image (cached)."""
        return self._cache[int(image_id)]

    def keypoints(self, image_id: int) -> np.ndarray:
        """[K, 2] keypoints of an image (uncached read)."""
        return np.asarray(self._rows("keypoints", image_id), np.float32)

    def descriptors(self, image_id: int) -> np.ndarray:
        """[K, D] descriptors of an image (uncached read)."""
        return np.asarray(self._rows("descriptors", image_id), np.float32)
