#!/usr/bin/env python3
"""Load test of `neuraloc serve`: requests per second and latency percentiles, as JSON.

Start the service first (`neuraloc serve MAP --addr 127.0.0.1:8080`), then e.g.
  bench/serve_bench.py --url http://127.0.0.1:8080 --image q.png --intrinsics 525,525,319.5,239.5 \
      --requests 64 --concurrency 4
Each request POSTs the same encoded image; the first `--warmup` requests (which fill the map's
candidate cache) are not counted. Standard library only.
"""
import argparse
import concurrent.futures as cf
import json
import statistics
import sys
import time
import urllib.error
import urllib.request


def one(url, body, ctype):
    req = urllib.request.Request(url, data=body, method="POST", headers={"Content-Type": ctype})
    t = time.perf_counter()
    try:
        with urllib.request.urlopen(req, timeout=120) as r:
            payload = json.loads(r.read())
            status = r.status
    except urllib.error.HTTPError as e:
        status, payload = e.code, None
    except OSError as e:
        status, payload = 0, {"error": str(e)}
    return status, (time.perf_counter() - t) * 1e3, payload


def pct(v, q):
    v = sorted(v)
    if not v:
        return None
    i = min(len(v) - 1, max(0, round(q / 100 * (len(v) - 1))))
    return v[i]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8080")
    ap.add_argument("--image", required=True)
    ap.add_argument("--intrinsics", required=True, help="fx,fy,cx,cy")
    ap.add_argument("--requests", type=int, default=64)
    ap.add_argument("--concurrency", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=4)
    a = ap.parse_args()
    body = open(a.image, "rb").read()
    ctype = "image/jpeg" if body[:2] == b"\xff\xd8" else "image/png"
    url = f"{a.url.rstrip('/')}/localize?intrinsics={a.intrinsics}"
    for _ in range(a.warmup):
        one(url, body, ctype)
    t0 = time.perf_counter()
    with cf.ThreadPoolExecutor(a.concurrency) as ex:
        results = list(ex.map(lambda _: one(url, body, ctype), range(a.requests)))
    wall = time.perf_counter() - t0
    lat = [ms for st, ms, _ in results if st == 200]
    statuses = {}
    for st, _, _ in results:
        statuses[str(st)] = statuses.get(str(st), 0) + 1
    server_ms = [p["total_ms"] for st, _, p in results if st == 200 and p]
    out = {
        "requests": a.requests,
        "concurrency": a.concurrency,
        "image_bytes": len(body),
        "statuses": statuses,
        "requests_per_s": a.requests / wall,
        "latency_ms": {"p50": pct(lat, 50), "p90": pct(lat, 90), "p99": pct(lat, 99),
                       "max": max(lat) if lat else None},
        "server_total_ms_median": statistics.median(server_ms) if server_ms else None,
        "localized": sum(1 for st, _, p in results if st == 200 and p and p.get("success")),
    }
    json.dump(out, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
