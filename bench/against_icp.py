#!/usr/bin/env python3
"""Localization errors measured against the depth-consistent poses as well as the ground truth.

`neuraloc dataset consistency DIR --split S --out icp.json` aligns every query's depth to the
mapping frames' depth (ICP, the mapping poses held fixed) and records the corrected pose.
Where a tracker's drift makes a query's ground truth disagree with the map, the corrected pose
is where a perfect localizer against that map would put the camera. This script reads an
`evaluate` report and that file and prints, for every variant, the median errors and recalls
against both references, on the queries that ICP aligned in all six directions.

    python3 bench/against_icp.py OUT/results.json icp.json [--json]

Only the standard library is used, so it runs wherever Python 3 does.
"""

import argparse
import json
import math
import sys

THRESHOLDS = [(1.0, 1.0), (2.0, 2.0), (5.0, 5.0), (10.0, 5.0)]


def rotation(q):
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]


def pose_error(estimate, reference):
    """(cm, deg) between two camera-to-world poses given as qw qx qy qz tx ty tz."""
    t_cm = 100.0 * math.dist(estimate[4:], reference[4:])
    a, b = rotation(estimate[:4]), rotation(reference[:4])
    # trace(A^T B) = sum of the element-wise products.
    trace = sum(a[i][j] * b[i][j] for i in range(3) for j in range(3))
    cos = max(-1.0, min(1.0, (trace - 1.0) / 2.0))
    return t_cm, math.degrees(math.acos(cos))


def median(values):
    values = sorted(values)
    n = len(values)
    if n == 0:
        return None
    mid = n // 2
    return values[mid] if n % 2 else 0.5 * (values[mid - 1] + values[mid])


def summary(errors):
    """Median and recalls; a failure is (inf, inf)."""
    n = len(errors)
    out = {
        "queries": n,
        "median_t_cm": median([e[0] for e in errors]),
        "median_r_deg": median([e[1] for e in errors]),
    }
    for t, r in THRESHOLDS:
        hits = sum(1 for et, er in errors if et <= t and er <= r)
        out[f"recall_{t:g}cm_{r:g}deg"] = hits / n if n else 0.0
    return out


def variants(results):
    yield results
    for v in results.get("variants", []):
        yield v


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", help="results.json written by neuraloc evaluate")
    parser.add_argument("consistency", help="JSON written by neuraloc dataset consistency --out")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = parser.parse_args()

    with open(args.results) as f:
        results = json.load(f)
    with open(args.consistency) as f:
        consistency = json.load(f)

    corrected = {}
    for frame in consistency["per_frame"]:
        a = frame.get("alignment")
        if a and a["degenerate_directions"] == 0:
            corrected[frame["name"]] = a["corrected_pose"]
    if not corrected:
        sys.exit(f"{args.consistency}: no query was aligned in all six directions")

    report = []
    for v in variants(results):
        records = [r for r in v["records"] if r["name"] in corrected]
        inf = (math.inf, math.inf)
        to_truth = [pose_error(r["estimate"], r["truth"]) if r["success"] else inf for r in records]
        to_icp = [
            pose_error(r["estimate"], corrected[r["name"]]) if r["success"] else inf
            for r in records
        ]
        report.append(
            {
                "variant": v["variant"],
                "queries_total": len(v["records"]),
                "against_truth": summary(to_truth),
                "against_icp": summary(to_icp),
            }
        )

    if args.json:
        json.dump(report, sys.stdout, indent=2)
        print()
        return
    print(f"{len(corrected)} queries aligned by ICP in all six directions")
    print("| variant | reference | median | 2cm/2deg | 5cm/5deg | 10cm/5deg |")
    print("|---|---|---|---|---|---|")
    for row in report:
        for key, label in (("against_truth", "ground truth"), ("against_icp", "ICP pose")):
            s = row[key]
            print(
                f"| {row['variant']} | {label} | {s['median_t_cm']:.2f} cm / "
                f"{s['median_r_deg']:.2f} deg | {100 * s['recall_2cm_2deg']:.1f} % | "
                f"{100 * s['recall_5cm_5deg']:.1f} % | {100 * s['recall_10cm_5deg']:.1f} % |"
            )


if __name__ == "__main__":
    main()
