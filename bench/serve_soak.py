#!/usr/bin/env python3
"""Soak and overload test of `neuraloc serve`: a mix of valid, malformed, oversized and slow
requests at a multiple of the sustainable rate for a fixed time, as JSON.

Start the service first (`neuraloc serve MAP --addr 127.0.0.1:8080`), then e.g.
  bench/serve_soak.py --url http://127.0.0.1:8080 --image q.png \
      --intrinsics 525,525,319.5,239.5 --duration 600 --overload 4

1. Warm-up: `--warmup` valid requests (they fill the candidate cache), then the sustainable
   rate is measured: `--calibrate` valid requests at the service's concurrency (`/health`'s
   threads), rate = requests / wall time. Then `--warmup-load` seconds of the soak's own
   traffic (below), whose answers are not counted: the service's memory reaches its working
   size under that load (connection buffers, the allocator's per-thread heaps), and the
   memory after it is the reference for the end.
2. Soak: requests arrive open-loop (a Poisson process, seeded) at `--overload` times that rate
   for `--duration` seconds; each is valid (a query image), malformed (a body that is no
   image), oversized (a Content-Length over the service's body limit) or slow (the head, then
   the body a byte every 0.5 s: a slow client that must not hold a worker), by `--mix`.
3. Report: answers by kind and status, connections closed without an answer, latency
   percentiles of admitted valid requests and of the 503s (from the request's last byte), other
   5xx, and the service's resident memory (`/metrics`): after the sequential requests, after
   the calibration, after the warm-up load, every `--memory-every` seconds of the soak, and at
   the end. A leak shows as growth through the soak; a plateau reached in the warm-up does
   not.

Loopback only; it stops by itself. Standard library only.
"""
import argparse
import concurrent.futures as cf
import json
import random
import select
import socket
import sys
import threading
import time
import urllib.parse
import urllib.request


def pct(v, q):
    v = sorted(v)
    if not v:
        return None
    i = min(len(v) - 1, max(0, round(q / 100 * (len(v) - 1))))
    return round(v[i], 1)


def metric(base, name):
    with urllib.request.urlopen(f"{base}/metrics", timeout=30) as r:
        for line in r.read().decode().splitlines():
            if line.startswith(name + " "):
                return float(line.split()[1])
    return None


def exchange(host, port, head, body, slow=False, timeout=120.0):
    """Sends one request on its own connection: (status or 0 when closed unanswered, ms from
    the first byte sent to the answer, ms from the last byte sent to the answer)."""
    t = time.perf_counter()
    sent = t
    try:
        with socket.create_connection((host, port), timeout=timeout) as s:
            s.sendall(head)
            if slow:
                # A byte every half second, until the service answers (its read timeout).
                for b in body:
                    if select.select([s], [], [], 0.5)[0]:
                        break
                    s.sendall(bytes([b]))
                    sent = time.perf_counter()
            elif body:
                try:
                    s.sendall(body)
                except OSError:
                    pass  # the service may answer (413) and close before the body is sent
            sent = time.perf_counter()
            data = b""
            while b"\r\n" not in data:
                chunk = s.recv(65536)
                if not chunk:
                    break
                data += chunk
            status = int(data.split(b" ", 2)[1]) if data.startswith(b"HTTP/") else 0
            answered = time.perf_counter()
            # Read the rest so that the answer is complete.
            while True:
                chunk = s.recv(65536)
                if not chunk:
                    break
    except (OSError, ValueError, IndexError):
        status, answered = 0, time.perf_counter()
    return status, (answered - t) * 1e3, (answered - sent) * 1e3


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8080")
    ap.add_argument("--image", required=True)
    ap.add_argument("--intrinsics", required=True, help="fx,fy,cx,cy")
    ap.add_argument("--duration", type=float, default=600.0, help="seconds of soak")
    ap.add_argument("--overload", type=float, default=4.0, help="times the sustainable rate")
    ap.add_argument("--mix", default="0.7,0.1,0.1,0.1", help="valid,malformed,oversized,slow")
    ap.add_argument("--warmup", type=int, default=8)
    ap.add_argument("--warmup-load", type=float, default=60.0,
                    help="seconds of the soak's traffic before the memory reference")
    ap.add_argument("--memory-every", type=float, default=30.0,
                    help="seconds between memory readings during the soak")
    ap.add_argument("--calibrate", type=int, default=16)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--max-clients", type=int, default=256, help="concurrent client sockets")
    ap.add_argument("--max-body-mib", type=int, default=32, help="the service's serve.max_body_mib")
    a = ap.parse_args()
    u = urllib.parse.urlparse(a.url)
    if u.hostname not in ("127.0.0.1", "localhost", "::1"):
        sys.exit("serve_soak.py only talks to a service on this machine (loopback)")
    host, port, base = u.hostname, u.port or 80, a.url.rstrip("/")
    image = open(a.image, "rb").read()
    ctype = "image/jpeg" if image[:2] == b"\xff\xd8" else "image/png"

    def head(length, kind="valid"):
        return (
            f"POST /localize?intrinsics={a.intrinsics} HTTP/1.1\r\nHost: {host}\r\n"
            f"Content-Type: {ctype}\r\nContent-Length: {length}\r\n"
            f"X-Request-Id: soak-{kind}\r\nConnection: close\r\n\r\n"
        ).encode()

    with urllib.request.urlopen(f"{base}/health", timeout=30) as r:
        health = json.loads(r.read())
    threads = int(health.get("threads") or 2)
    max_body = a.max_body_mib << 20
    requests = {
        "valid": lambda: exchange(host, port, head(len(image)), image),
        "malformed": lambda: exchange(
            host, port, head(4096, "malformed"), b"this is not an image " * 195 + b"x" * 1
        ),
        "oversized": lambda: exchange(host, port, head(max_body + 1, "oversized"), b"x" * 65536),
        "slow": lambda: exchange(host, port, head(64, "slow"), b"x" * 64, slow=True),
    }

    for _ in range(a.warmup):
        requests["valid"]()
    rss_warm = metric(base, "neuraloc_resident_memory_bytes")
    t0 = time.perf_counter()
    with cf.ThreadPoolExecutor(threads) as ex:
        calib = list(ex.map(lambda _: requests["valid"](), range(a.calibrate)))
    sustainable = a.calibrate / (time.perf_counter() - t0)
    rss_calibrated = metric(base, "neuraloc_resident_memory_bytes")
    rate = a.overload * sustainable

    kinds = list(requests)
    weights = [float(w) for w in a.mix.split(",")]
    rng = random.Random(a.seed)

    def offer(duration, on_tick=None):
        """The open-loop traffic for `duration` seconds: (results, requests not sent because
        every client socket was busy, seconds until every answer was in)."""
        results = []
        lock = threading.Lock()
        pool = cf.ThreadPoolExecutor(a.max_clients)
        slots = threading.BoundedSemaphore(a.max_clients)
        skipped = 0

        def run(kind):
            try:
                status, ms, after_sent_ms = requests[kind]()
                with lock:
                    results.append((kind, status, ms, after_sent_ms))
            finally:
                slots.release()

        start = time.perf_counter()
        next_t, next_tick = start, start + a.memory_every
        while True:
            next_t += rng.expovariate(rate)
            if next_t - start > duration:
                break
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            if on_tick and time.perf_counter() >= next_tick:
                on_tick(time.perf_counter() - start)
                next_tick += a.memory_every
            kind = rng.choices(kinds, weights)[0]
            if not slots.acquire(blocking=False):
                skipped += 1  # every client socket busy: the generator cannot keep the rate
                continue
            pool.submit(run, kind)
        pool.shutdown(wait=True)
        return results, skipped, time.perf_counter() - start

    offer(a.warmup_load)
    # The reference for the end: the memory once the soak's own traffic has run for a while.
    rss_start = metric(base, "neuraloc_resident_memory_bytes")
    readings = []

    def reading(t):
        rss = metric(base, "neuraloc_resident_memory_bytes")
        readings.append([round(t), rss and round(rss / 2**20, 1)])

    results, skipped, soak_s = offer(a.duration, reading)
    rss_end = metric(base, "neuraloc_resident_memory_bytes")

    by_kind = {}
    for kind, status, _, _ in results:
        d = by_kind.setdefault(kind, {})
        d[str(status)] = d.get(str(status), 0) + 1
    admitted = [ms for k, st, ms, _ in results if k == "valid" and st == 200]
    # From the request's last byte: a slow client's 503 comes once its (legal, slow) body is in.
    busy = [after for _, st, _, after in results if st == 503]
    out = {
        "duration_s": round(soak_s, 1),
        "sustainable_requests_per_s": round(sustainable, 2),
        "offered_requests_per_s": round(rate, 2),
        "calibration_statuses": sorted({str(st) for st, _, _ in calib}),
        "requests": len(results),
        "not_sent_client_limit": skipped,
        "answers_by_kind_and_status": by_kind,
        "served_valid_per_s": round(len(admitted) / soak_s, 2),
        "unanswered_connections": sum(1 for _, st, _, _ in results if st == 0),
        "server_errors_other_than_503": sum(
            1 for _, st, _, _ in results if st >= 500 and st != 503
        ),
        "admitted_valid_latency_ms": {
            "p50": pct(admitted, 50),
            "p90": pct(admitted, 90),
            "p99": pct(admitted, 99),
            "max": pct(admitted, 100),
        },
        "busy_503_after_request_ms": {"p50": pct(busy, 50), "p99": pct(busy, 99),
                                      "max": pct(busy, 100)},
        "resident_mib_after_sequential_warmup": rss_warm and round(rss_warm / 2**20, 1),
        "resident_mib_after_calibration": rss_calibrated and round(rss_calibrated / 2**20, 1),
        "warmup_load_s": a.warmup_load,
        "resident_mib_after_warmup": rss_start and round(rss_start / 2**20, 1),
        "resident_mib_during_soak": readings,
        "resident_mib_at_end": rss_end and round(rss_end / 2**20, 1),
        "resident_end_over_start": rss_start and rss_end and round(rss_end / rss_start, 3),
    }
    json.dump(out, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
