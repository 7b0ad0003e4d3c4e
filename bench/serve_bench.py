#!/usr/bin/env python3
"""Load test of `neuraloc serve`: requests per second and latency percentiles, as JSON.

Start the service first (`neuraloc serve MAP --addr 127.0.0.1:8080`), then e.g.
  bench/serve_bench.py --url http://127.0.0.1:8080 --image q1.jpg --image q2.jpg \
      --intrinsics 525,525,320,240 --requests 64 --concurrency 4
Each client is a thread with its own HTTP/1.1 connection, kept alive across its requests
(`--no-keep-alive`: a new connection per request); the clients POST the given images in turn.
The first `--warmup` requests (which fill the map's candidate cache) are not counted.
Standard library only.
"""
import argparse
import concurrent.futures as cf
import http.client
import json
import statistics
import sys
import threading
import time
import urllib.parse


class Client:
    """One connection (re-opened when the server closes it)."""

    def __init__(self, url, keep_alive):
        u = urllib.parse.urlsplit(url)
        self.host, self.port, self.keep_alive = u.hostname, u.port or 80, keep_alive
        self.conn = None
        self.connections = 0

    def post(self, path, body, ctype):
        headers = {"Content-Type": ctype}
        if not self.keep_alive:
            headers["Connection"] = "close"
        t = time.perf_counter()
        for attempt in range(2):
            if self.conn is None:
                self.conn = http.client.HTTPConnection(self.host, self.port, timeout=120)
                self.connections += 1
            try:
                self.conn.request("POST", path, body=body, headers=headers)
                r = self.conn.getresponse()
                data = r.read()
                if r.will_close or not self.keep_alive:
                    self.conn.close()
                    self.conn = None
                try:
                    payload = json.loads(data)
                except ValueError:
                    payload = None
                return r.status, (time.perf_counter() - t) * 1e3, payload
            except (OSError, http.client.HTTPException) as e:
                # A kept-alive connection the server closed while idle: once more, fresh.
                self.conn = None
                if attempt == 1:
                    return 0, (time.perf_counter() - t) * 1e3, {"error": str(e)}


def pct(v, q):
    v = sorted(v)
    if not v:
        return None
    i = min(len(v) - 1, max(0, round(q / 100 * (len(v) - 1))))
    return v[i]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8080")
    ap.add_argument("--image", required=True, action="append",
                    help="a query image (repeat for several; the clients cycle through them)")
    ap.add_argument("--intrinsics", required=True, help="fx,fy,cx,cy")
    ap.add_argument("--requests", type=int, default=64)
    ap.add_argument("--concurrency", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=4)
    ap.add_argument("--no-keep-alive", action="store_true",
                    help="a new connection per request (Connection: close)")
    a = ap.parse_args()
    bodies = []
    for p in a.image:
        b = open(p, "rb").read()
        bodies.append((b, "image/jpeg" if b[:2] == b"\xff\xd8" else "image/png"))
    path = f"/localize?intrinsics={a.intrinsics}"
    keep_alive = not a.no_keep_alive
    local = threading.local()
    clients = []

    def client():
        if not hasattr(local, "c"):
            local.c = Client(a.url, keep_alive)
            clients.append(local.c)
        return local.c

    warm = Client(a.url, keep_alive)
    for i in range(a.warmup):
        warm.post(path, *bodies[i % len(bodies)])
    t0 = time.perf_counter()
    with cf.ThreadPoolExecutor(a.concurrency) as ex:
        results = list(ex.map(lambda i: client().post(path, *bodies[i % len(bodies)]),
                              range(a.requests)))
    wall = time.perf_counter() - t0
    lat = [ms for st, ms, _ in results if st == 200]
    statuses = {}
    for st, _, _ in results:
        statuses[str(st)] = statuses.get(str(st), 0) + 1
    server_ms = [p["total_ms"] for st, _, p in results if st == 200 and p]
    out = {
        "requests": a.requests,
        "concurrency": a.concurrency,
        "keep_alive": keep_alive,
        "connections": sum(c.connections for c in clients),
        "images": len(bodies),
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
