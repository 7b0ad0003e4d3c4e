"""The Python package on a real (small, synthetic) map: the README's example as written, the
answers' conventions against the ground truth, the same poses by every path, the errors, and
the GIL released while Rust works."""

import os
import re
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import neuraloc

REPO = Path(__file__).resolve().parents[2]

# The feature cache of these tests' maps goes to a folder of their own, not the user's.
os.environ.setdefault("NEURALOC_CACHE", tempfile.mkdtemp(prefix="neuraloc-test-cache-"))


def python_blocks(readme: Path):
    return re.findall(r"```python\n(.*?)```", readme.read_text(), flags=re.S)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A synthetic room and its map (a quick one: few iterations)."""
    d = tmp_path_factory.mktemp("room")
    neuraloc.synth_room(d / "room", seed=3, frames=12, queries=3, width=320, height=240)
    phases = []
    report = neuraloc.build_map(
        d / "room",
        d / "room.nlmap",
        iterations=300,
        progress=lambda phase, done, total, message: phases.append(phase),
    )
    return d, report, phases


def truth_of(room_dir: Path, name: str) -> np.ndarray:
    """The camera-to-world pose of a frame, from its own-data pose file."""
    rows = (room_dir / f"{name}.pose.txt").read_text().split("\n")
    return np.array([[float(v) for v in r.split()] for r in rows if r.strip()])


def test_the_readme_example_runs_as_written(tmp_path, monkeypatch):
    blocks = python_blocks(REPO / "README.md")
    assert blocks, "the README has no Python example"
    # The package's own README shows the same example.
    assert blocks[0] in python_blocks(REPO / "python" / "README.md")
    monkeypatch.chdir(tmp_path)
    exec(compile(blocks[0], "README.md", "exec"), {})
    assert (tmp_path / "room.nlmap").is_file()


def test_build_map_reports_and_calls_progress(room):
    _, report, phases = room
    assert report["keyframes"] == 12
    assert report["map_bytes"] > 0
    for phase in ("features", "training"):
        assert phase in phases


def test_localize_gives_the_true_pose_in_both_conventions(room):
    d, _, _ = room
    loc = neuraloc.Localizer(d / "room.nlmap")
    fx, fy, cx, cy, w, h = loc.camera
    assert (w, h) == (320, 240)
    name = "query/frame-000001"
    r = loc.localize(d / "room" / f"{name}.color.png", np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]))
    assert r.success, r.failure
    truth = truth_of(d / "room", name)
    assert np.linalg.norm(r.T_world_cam[:3, 3] - truth[:3, 3]) < 0.02
    # qvec, tvec map the world into the camera: the camera centre goes to the origin.
    qw, qx, qy, qz = r.qvec
    R = np.array(
        [
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
        ]
    )
    assert np.allclose(R @ r.T_world_cam[:3, 3] + r.tvec, 0, atol=1e-9)
    assert np.allclose(R.T, r.T_world_cam[:3, :3], atol=1e-9)
    # The inliers reproject onto their pixels at the pose.
    assert r.points2D.shape == (r.inliers, 2) and r.points3D.shape == (r.inliers, 3)
    cam = (r.points3D - r.T_world_cam[:3, 3]) @ r.T_world_cam[:3, :3]
    pix = np.stack([fx * cam[:, 0] / cam[:, 2] + cx, fy * cam[:, 1] / cam[:, 2] + cy], axis=1)
    assert np.median(np.linalg.norm(pix - r.points2D, axis=1)) < 2.0
    assert set(r.stage_ms) >= {"features", "retrieval", "graph", "pnp"}
    assert r.retrieved and r.retrieved[0][0].startswith("mapping/")
    assert "inliers=" in repr(r)


def test_every_path_gives_the_same_pose(room):
    d, _, _ = room
    loc = neuraloc.Localizer(d / "room.nlmap")
    path = d / "room" / "query/frame-000002.color.png"
    from_path = loc.localize(path)
    rgb, w, h = neuraloc._neuraloc.read_rgb(str(path))
    array = np.frombuffer(rgb, dtype=np.uint8).reshape(h, w, 3)
    from_array = loc.localize(array)
    assert np.array_equal(from_path.T_world_cam, from_array.T_world_cam)
    # With the previous answer as a prior: the keyframes near it are searched first, so the pose
    # may rest on other keyframes than retrieval's (this quick map: 1.9 cm apart, the prior's
    # 0.2 cm from the truth and retrieval's 1.9), and is held to the truth instead.
    near = loc.localize(array, prior=from_path.T_world_cam)
    assert near.success and near.raw["prior"] is not None
    truth = truth_of(d / "room", "query/frame-000002")
    assert np.linalg.norm(near.T_world_cam[:3, 3] - truth[:3, 3]) < 0.02
    # evaluate localizes the same way.
    results = neuraloc.evaluate(d / "room.nlmap", d / "room", out=d / "eval")
    assert results["queries"] == 3 and results["failures"] == 0
    record = next(r for r in results["records"] if r["name"] == "query/frame-000002")
    qw, qx, qy, qz, tx, ty, tz = record["estimate"]
    assert np.allclose([tx, ty, tz], from_path.T_world_cam[:3, 3], atol=1e-9)
    assert (d / "eval" / "index.html").is_file() and (d / "eval" / "estimates.txt").is_file()
    assert results["median_t_cm"] < 2.0


def test_the_colmap_export_loads_in_pycolmap(room):
    try:
        import pycolmap
    except ImportError:
        assert os.environ.get("CI") != "true", "CI=true but pycolmap is not installed"
        pytest.skip("pycolmap is not installed")
    d, _, _ = room
    results = neuraloc.evaluate(d / "room.nlmap", d / "room", out=d / "eval_colmap")
    model = pycolmap.Reconstruction(str(d / "eval_colmap" / "colmap"))
    by_name = {im.name: im for im in model.images.values()}
    fx, fy, cx, cy, w, h = neuraloc.Localizer(d / "room.nlmap").camera
    assert len(by_name) == results["queries"] - results["failures"] == 3
    for r in results["records"]:
        im = by_name[r["name"] + ".color.png"]
        assert (d / "room" / im.name).is_file()
        centre = np.asarray(im.projection_center())
        assert np.allclose(centre, r["estimate"][4:7], atol=1e-9)
        camera = model.cameras[im.camera_id]
        assert (camera.width, camera.height) == (w, h)
        # COLMAP's pixel centres are half a pixel off neuraloc's.
        assert np.allclose(camera.params[2:4], [cx + 0.5, cy + 0.5])


def test_errors_are_neuraloc_errors_with_the_reason(room, tmp_path):
    d, _, _ = room
    with pytest.raises(neuraloc.NeuralocError, match="missing.nlmap"):
        neuraloc.Localizer(tmp_path / "missing.nlmap")
    bad = tmp_path / "bad.nlmap"
    bad.write_bytes(b"not a map")
    with pytest.raises(neuraloc.NeuralocError, match="bad.nlmap"):
        neuraloc.Localizer(bad)
    loc = neuraloc.Localizer(d / "room.nlmap")
    with pytest.raises(neuraloc.NeuralocError, match="HxWx3"):
        loc.localize(np.zeros((240, 320), dtype=np.uint8))
    with pytest.raises(neuraloc.NeuralocError, match="uint8"):
        loc.localize(np.zeros((240, 320, 3), dtype=np.float32))
    with pytest.raises(neuraloc.NeuralocError, match="the map's camera is 320x240"):
        loc.localize(np.zeros((100, 100, 3), dtype=np.uint8))
    with pytest.raises(neuraloc.NeuralocError, match="intrinsics"):
        loc.localize(np.zeros((240, 320, 3), dtype=np.uint8), (1.0, 2.0))
    with pytest.raises(neuraloc.NeuralocError, match="intrinsics"):
        loc.localize(np.zeros((240, 320, 3), dtype=np.uint8), (-5.0, 5.0, 1.0, 1.0))
    with pytest.raises(neuraloc.NeuralocError, match="prior"):
        loc.localize(np.zeros((240, 320, 3), dtype=np.uint8), prior=np.zeros((4, 4)))
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG not really")
    with pytest.raises(neuraloc.NeuralocError, match="broken.png"):
        loc.localize(broken)
    with pytest.raises(neuraloc.NeuralocError, match="no_such_dataset"):
        neuraloc.build_map(tmp_path / "no_such_dataset", tmp_path / "x.nlmap")
    assert not (tmp_path / "x.nlmap").exists()
    # A black image is an answer without a pose, not an exception.
    r = loc.localize(np.zeros((240, 320, 3), dtype=np.uint8))
    assert not r.success and r.failure and r.T_world_cam is None and r.qvec is None


def test_the_gil_is_released_while_rust_works(room):
    d, _, _ = room
    loc = neuraloc.Localizer(d / "room.nlmap")
    rgb, w, h = neuraloc._neuraloc.read_rgb(str(d / "room" / "query/frame-000000.color.png"))
    fx, fy, cx, cy, _, _ = loc.camera
    stamps = []
    done = threading.Event()

    def tick():
        while not done.is_set():
            stamps.append(time.perf_counter())
            time.sleep(0.001)

    ticker = threading.Thread(target=tick)
    ticker.start()
    time.sleep(0.05)
    t0 = time.perf_counter()
    loc._native.localize(rgb, w, h, (fx, fy, cx, cy), None)
    t1 = time.perf_counter()
    done.set()
    ticker.join()
    # A thread holding the GIL would stop every other Python thread for the whole call.
    inside = [t for t in stamps if t0 + 0.02 < t < t1 - 0.02]
    assert t1 - t0 > 0.06, "the call was too short to tell"
    assert len(inside) >= 10, f"{len(inside)} ticks during a {1000 * (t1 - t0):.0f} ms call"
