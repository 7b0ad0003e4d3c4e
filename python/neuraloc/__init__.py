"""neuraloc: 6-DoF visual localization of a colour image in a neural implicit map, on a CPU.

Build a map from posed RGB-D frames, then localize images in it::

    import neuraloc

    neuraloc.build_map("room/", "room.nlmap")
    loc = neuraloc.Localizer("room.nlmap")
    r = loc.localize("query.png", (525.0, 525.0, 319.5, 239.5))
    if r.success:
        print(r.T_world_cam)          # 4x4 camera-to-world
        print(r.qvec, r.tvec)         # COLMAP's world-to-camera quaternion and translation

The work happens in Rust (the ``neuraloc`` crate) with the GIL released, so other Python
threads run meanwhile. Every error is a :class:`NeuralocError` with the Rust message.
"""

from __future__ import annotations

import json
import os
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from . import _neuraloc
from ._neuraloc import NeuralocError

__all__ = [
    "Localization",
    "Localizer",
    "NeuralocError",
    "build_map",
    "evaluate",
    "synth_room",
]

PathLike = Union[str, "os.PathLike[str]"]
Intrinsics = Union[Sequence[float], np.ndarray]


def _path(p: Optional[PathLike]) -> Optional[str]:
    return None if p is None else os.fspath(p)


def build_map(
    dataset_dir: PathLike,
    out: PathLike,
    split: str = "official",
    config: Optional[PathLike] = None,
    progress: Optional[Callable[[str, int, int, str], Any]] = None,
    models: Optional[PathLike] = None,
    iterations: Optional[int] = None,
) -> Dict[str, Any]:
    """Builds the neural map of a dataset folder's mapping frames into ``out``.

    ``dataset_dir`` is any folder ``neuraloc dataset info`` reads (7-Scenes, 12-Scenes,
    ScanNet, nerfstudio, own data, ...), ``split`` names which frames map (``"official"``,
    ``"all"``, ``"blocks"``, ... or a split file), ``config`` a neuraloc TOML file (see
    ``neuraloc config print``), ``models`` the weights folder (default: the config's, else
    ``NEURALOC_MODELS`` or ``shared/models``). ``progress(phase, done, total, message)`` is
    called as the run goes; ``iterations`` replaces the config's training iterations (fewer:
    a quicker, coarser map). An interrupted run resumes from its checkpoint when called again.

    Returns the map report (what ``<out>.json`` holds) as a dict.
    """
    text = _neuraloc.build_map(
        os.fspath(dataset_dir),
        os.fspath(out),
        split,
        _path(config),
        _path(models),
        progress,
        iterations,
    )
    return json.loads(text)


def evaluate(
    map_path: PathLike,
    dataset_dir: PathLike,
    split: str = "official",
    out: Optional[PathLike] = None,
    config: Optional[PathLike] = None,
    models: Optional[PathLike] = None,
    limit: Optional[int] = None,
) -> Dict[str, Any]:
    """Localizes every query frame of ``dataset_dir`` in the map and scores the poses.

    Returns the results (what ``neuraloc evaluate`` writes to ``results.json``: the summary
    with median errors and recalls, and a record per query) as a dict; with ``out``, also
    writes the report there (``index.html``, ``results.md``, ``estimates.txt``, ...).
    ``limit`` evaluates the first queries only.
    """
    text = _neuraloc.evaluate(
        os.fspath(map_path),
        os.fspath(dataset_dir),
        split,
        _path(out),
        _path(config),
        _path(models),
        limit,
    )
    return json.loads(text)


def synth_room(
    out: PathLike,
    seed: int = 0,
    frames: int = 20,
    queries: int = 10,
    width: int = 640,
    height: int = 480,
) -> None:
    """Writes a synthetic room (rendered RGB-D frames with exact poses) in neuraloc's own-data
    format: ``frames`` mapping and ``queries`` query frames of ``width`` x ``height``."""
    _neuraloc.synth_room(os.fspath(out), seed, frames, queries, width, height)


def _intrinsics(k: Intrinsics) -> Tuple[float, float, float, float]:
    a = np.asarray(k, dtype=np.float64)
    if a.shape == (3, 3):
        return (float(a[0, 0]), float(a[1, 1]), float(a[0, 2]), float(a[1, 2]))
    if a.shape == (4,):
        return (float(a[0]), float(a[1]), float(a[2]), float(a[3]))
    raise NeuralocError(
        f"intrinsics: expected (fx, fy, cx, cy) or a 3x3 matrix, got shape {a.shape}"
    )


def _rgb(image: Union[PathLike, np.ndarray]) -> Tuple[bytes, int, int]:
    if isinstance(image, (str, os.PathLike)):
        data, width, height = _neuraloc.read_rgb(os.fspath(image))
        return data, width, height
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3:
        raise NeuralocError(f"image: expected an HxWx3 array, got shape {a.shape}")
    if a.dtype != np.uint8:
        raise NeuralocError(f"image: expected uint8 values, got {a.dtype}")
    return np.ascontiguousarray(a).tobytes(), int(a.shape[1]), int(a.shape[0])


class Localization:
    """The answer for one image.

    Attributes:
        success: whether a pose was found.
        failure: why not (``None`` on success).
        T_world_cam: the camera-to-world pose as a 4x4 array (``None`` on failure).
        qvec, tvec: the world-to-camera rotation (``qw, qx, qy, qz``) and translation, as
            COLMAP and the localization benchmarks write them (``None`` on failure).
        inliers, matches: PnP inliers, and the 2D-3D matches PnP was given.
        points2D, points3D: the inlier matches, an (N, 2) array of image pixels and an
            (N, 3) array of map points (world, metres); ``point_ids`` their map indices.
        stage_ms: milliseconds per stage; ``total_ms`` in all.
        retrieved: the retrieved keyframes' ``(name, score)``, best first.
        submap: the submap the pose is from (maps of several submaps).
        raw: the whole answer as the HTTP service gives it.
    """

    def __init__(self, raw: Dict[str, Any]):
        self.raw = raw
        self.success: bool = bool(raw["success"])
        self.failure: Optional[str] = raw.get("failure")
        m = raw.get("t_world_cam")
        self.T_world_cam: Optional[np.ndarray] = None if m is None else np.array(m)
        q, t = raw.get("qvec"), raw.get("tvec")
        self.qvec: Optional[np.ndarray] = None if q is None else np.array(q)
        self.tvec: Optional[np.ndarray] = None if t is None else np.array(t)
        self.inliers: int = int(raw["inliers"])
        self.matches: int = int(raw["matches"])
        self.points2D: np.ndarray = np.array(raw["points2D"], dtype=np.float64).reshape(-1, 2)
        self.points3D: np.ndarray = np.array(raw["points3D"], dtype=np.float64).reshape(-1, 3)
        self.point_ids: np.ndarray = np.array(raw["point_ids"], dtype=np.int64)
        self.stage_ms: Dict[str, float] = dict(raw["stage_ms"])
        self.total_ms: float = float(raw["total_ms"])
        self.retrieved: List[Tuple[str, float]] = [
            (r["name"], float(r["score"])) for r in raw["retrieved"]
        ]
        self.submap: Optional[int] = raw.get("submap")

    def __repr__(self) -> str:
        if not self.success:
            return f"Localization(failure={self.failure!r})"
        c = self.T_world_cam[:3, 3]
        return (
            f"Localization(centre=[{c[0]:.4f}, {c[1]:.4f}, {c[2]:.4f}], "
            f"inliers={self.inliers}, matches={self.matches}, {self.total_ms:.1f} ms)"
        )


class Localizer:
    """A map opened with the networks it was built with.

    ``config`` is a neuraloc TOML file (its ``[localize]`` and ``[features]`` sections are
    used), ``models`` the weights folder. One Localizer serves any number of threads.
    """

    def __init__(
        self,
        map_path: PathLike,
        config: Optional[PathLike] = None,
        models: Optional[PathLike] = None,
    ):
        self._native = _neuraloc.Localizer(os.fspath(map_path), _path(config), _path(models))

    @property
    def camera(self) -> Tuple[float, float, float, float, int, int]:
        """The mapping camera: ``(fx, fy, cx, cy, width, height)``."""
        return self._native.camera()

    def localize(
        self,
        image: Union[PathLike, np.ndarray],
        intrinsics: Optional[Intrinsics] = None,
        prior: Optional[np.ndarray] = None,
    ) -> Localization:
        """Localizes one colour image.

        ``image``: an HxWx3 uint8 RGB array, or the path of a PNG or JPEG file.
        ``intrinsics``: ``(fx, fy, cx, cy)`` or a 3x3 matrix; default: the mapping camera's
        (the image must then have its size). ``prior``: a camera-to-world 4x4 pose near which
        to search first (e.g. the previous frame's ``T_world_cam`` in a video).
        """
        rgb, width, height = _rgb(image)
        if intrinsics is None:
            fx, fy, cx, cy, w, h = self.camera
            if (w, h) != (width, height):
                raise NeuralocError(
                    f"image: {width}x{height}, but the map's camera is {w}x{h}; "
                    "pass intrinsics=(fx, fy, cx, cy)"
                )
            k = (fx, fy, cx, cy)
        else:
            k = _intrinsics(intrinsics)
        p = None
        if prior is not None:
            a = np.asarray(prior, dtype=np.float64)
            if a.shape != (4, 4):
                raise NeuralocError(f"prior: expected a 4x4 pose, got shape {a.shape}")
            p = [float(v) for v in a.reshape(-1)]
        return Localization(json.loads(self._native.localize(rgb, width, height, k, p)))
