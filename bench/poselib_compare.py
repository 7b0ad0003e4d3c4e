#!/usr/bin/env python3
"""Side-by-side comparison of neuraloc's LO-RANSAC absolute pose with PoseLib's.

1. `neuraloc bench geometry --write-problems FILE` writes the seeded problems (the binary
   format documented in crates/neuraloc-geometry/src/bench.rs);
2. every problem goes through `poselib.estimate_absolute_pose` with the same pixel threshold;
3. `neuraloc bench geometry --json --problems FILE` runs neuraloc on the same file;
4. both are printed as one JSON array of records with an `impl` key (`neuraloc` / `poselib`).

Requires `pip install poselib numpy`. Usage:
    NEURALOC_BIN=target/release/neuraloc python3 bench/poselib_compare.py --repeats 3
Timings are per call on one thread; run it on a quiet
machine and repeat (--repeats) to see the spread.
"""

import argparse
import json
import math
import os
import struct
import subprocess
import sys
import tempfile
import time

try:
    import numpy as np
    import poselib  # noqa: F401  (imported here only to fail early with a clear message)
except ImportError as e:  # pragma: no cover
    raise SystemExit(f"{e}: this script needs `pip install poselib numpy`")

SUCCESS_ROT_DEG = 1.0
SUCCESS_TRANS_REL = 0.01
MAGIC = b"NLPNPv1\n"


def read_problems(path):
    """Yields (label, header dict, points2d, points3d) for every problem of the file."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:8] != MAGIC:
        raise SystemExit(f"{path}: not a neuraloc PnP problem file (bad magic)")
    pos = 8
    (count,) = struct.unpack_from("<Q", data, pos)
    pos += 8
    (threshold,) = struct.unpack_from("<d", data, pos)
    pos += 8
    problems = []
    for index in range(count):
        try:
            (label_len,) = struct.unpack_from("<I", data, pos)
            pos += 4
            label = data[pos : pos + label_len].decode("utf-8")
            pos += label_len
            (n,) = struct.unpack_from("<Q", data, pos)
            pos += 8
            h = struct.unpack_from("<16d", data, pos)
            pos += 16 * 8
            p2 = np.frombuffer(data, dtype="<f8", count=2 * n, offset=pos).reshape(n, 2)
            pos += 16 * n
            p3 = np.frombuffer(data, dtype="<f8", count=3 * n, offset=pos).reshape(n, 3)
            pos += 24 * n
        except (struct.error, ValueError) as e:
            raise SystemExit(f"{path}: truncated or corrupt at problem {index}: {e}")
        header = dict(
            fx=h[0], fy=h[1], cx=h[2], cy=h[3], width=int(h[4]), height=int(h[5]),
            outlier_ratio=h[6], noise_px=h[7], scene_depth=h[8],
            q_world_cam=np.array(h[9:13]), t_world_cam=np.array(h[13:16]),
        )
        problems.append((label, header, np.ascontiguousarray(p2), np.ascontiguousarray(p3)))
    if pos != len(data):
        raise SystemExit(f"{path}: trailing bytes after the last problem")
    return threshold, problems


def quat_to_matrix(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def median_with_failures(values):
    """Median with None as +inf; None when the median is infinite (as the Rust side)."""
    if not values:
        return None
    v = sorted(math.inf if x is None else x for x in values)
    n = len(v)
    m = v[n // 2] if n % 2 == 1 else 0.5 * (v[n // 2 - 1] + v[n // 2])
    return m if math.isfinite(m) else None


def run_poselib(threshold, problems, ransac_extra):
    import poselib

    cases = {}
    order = []
    for label, h, p2, p3 in problems:
        camera = {"model": "PINHOLE", "width": h["width"], "height": h["height"],
                  "params": [h["fx"], h["fy"], h["cx"], h["cy"]]}
        ransac = {"max_reproj_error": threshold, **ransac_extra}
        t0, c0 = time.perf_counter(), time.thread_time()
        pose, info = poselib.estimate_absolute_pose(p2, p3, camera, ransac, {})
        ms = (time.perf_counter() - t0) * 1e3
        cpu_ms = (time.thread_time() - c0) * 1e3
        r_wc = quat_to_matrix(h["q_world_cam"])
        c_true = h["t_world_cam"]
        r_est = np.asarray(pose.R)  # world -> camera
        t_est = np.asarray(pose.t)
        ok_pose = info.get("num_inliers", 0) > 0 and np.all(np.isfinite(r_est))
        if ok_pose:
            # Rotation error: angle of R_est (world->cam) times R_true(world->cam)^T.
            d = r_est @ r_wc
            rot = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(d) - 1) / 2))))
            c_est = -r_est.T @ t_est
            trans = float(np.linalg.norm(c_est - c_true)) / h["scene_depth"]
        else:
            rot = trans = None
        if label not in cases:
            cases[label] = dict(n=len(p2), h=h, rot=[], trans=[], ms=[], cpu=[], its=[], ok=0)
            order.append(label)
        c = cases[label]
        c["rot"].append(rot)
        c["trans"].append(trans)
        c["ms"].append(ms)
        c["cpu"].append(cpu_ms)
        c["its"].append(info.get("iterations", float("nan")))
        if rot is not None and rot < SUCCESS_ROT_DEG and trans < SUCCESS_TRANS_REL:
            c["ok"] += 1
    records = []
    for label in order:
        c = cases[label]
        count = len(c["ms"])
        records.append({
            "impl": "poselib",
            "case": label,
            "n": c["n"],
            "outlier_ratio": c["h"]["outlier_ratio"],
            "noise_px": c["h"]["noise_px"],
            "threshold_px": threshold,
            "problems": count,
            "success_rate": c["ok"] / count,
            "median_rot_deg": median_with_failures(c["rot"]),
            "median_trans_rel": median_with_failures(c["trans"]),
            "ms_per_call": sum(c["ms"]) / count,
            "median_ms": float(np.median(c["ms"])),
            "cpu_ms_per_call": sum(c["cpu"]) / count,
            "median_iterations": float(np.median(c["its"])),
            "note": json.dumps(ransac_extra) if ransac_extra else "PoseLib defaults",
        })
    return records


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--neuraloc", default=os.environ.get("NEURALOC_BIN", "neuraloc"),
                    help="the neuraloc binary (default: $NEURALOC_BIN or neuraloc on PATH)")
    ap.add_argument("--problems-per-case", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threshold-px", type=float, default=4.0)
    ap.add_argument("--repeats", type=int, default=1, help="run both implementations this many times")
    ap.add_argument("--poselib-min-iterations", type=int, default=None,
                    help="also run PoseLib with this min_iterations (e.g. neuraloc's 100)")
    ap.add_argument("--file", default=None, help="problem file to write/read (default: a temp file)")
    args = ap.parse_args()

    tmpdir = tempfile.mkdtemp(prefix="neuraloc-poselib-")
    path = args.file or os.path.join(tmpdir, "problems.bin")
    subprocess.run([args.neuraloc, "bench", "geometry", "--write-problems", path,
                    "--problems-per-case", str(args.problems_per_case), "--seed", str(args.seed),
                    "--threshold-px", str(args.threshold_px)], check=True)
    threshold, problems = read_problems(path)
    records = []
    for rep in range(args.repeats):
        out = subprocess.run([args.neuraloc, "bench", "geometry", "--json", "--no-assignment",
                              "--problems", path], check=True, capture_output=True, text=True)
        for r in json.loads(out.stdout):
            r["repeat"] = rep
            records.append(r)
        for r in run_poselib(threshold, problems, {}):
            r["repeat"] = rep
            records.append(r)
        if args.poselib_min_iterations is not None:
            for r in run_poselib(threshold, problems, {"min_iterations": args.poselib_min_iterations}):
                r["impl"] = "poselib"
                r["repeat"] = rep
                records.append(r)
    records.sort(key=lambda r: (r["repeat"], r["n"], r["outlier_ratio"], r["impl"], r["note"]))
    print(json.dumps(records, indent=1))
    if args.file is None:
        os.remove(path)
        os.rmdir(tmpdir)


if __name__ == "__main__":
    sys.exit(main())
