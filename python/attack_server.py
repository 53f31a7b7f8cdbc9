"""Replays the attacks of issue 11 against a running `gaussvla serve` and reports the server's
resident memory (from its /metrics) before and after each.

1. `nils`: CONNECTIONS connections at once each send one 16 MiB frame holding a msgpack list of
   about 16 M nils (before the fix: decoded in full, +1.3 GiB per frame).
2. `prompts`: COUNT valid requests with distinct long prompts (before the fix: 150 prompts of
   4 MiB grew the server by 636 MiB, kept to the end); longer ones than the limit are refused.
3. `depth`: a valid request whose depth holds one pixel of 1e38 m (before the fix: answered with
   NaN actions).

    python python/attack_server.py --port 8000 [--api-key KEY] [--out attacks.json]

Exits non-zero when any reply carries a non-finite action or the server stops answering.
"""

import argparse
import json
import sys
import threading
import time
import urllib.request

import numpy as np
from openpi_client import msgpack_numpy
import websockets.sync.client

from gaussvla_sim.stats import write_text_atomic


def metrics(url: str, key: str | None) -> dict:
    req = urllib.request.Request(url + "/metrics", headers={"Authorization": f"Api-Key {key}"} if key else {})
    text = urllib.request.urlopen(req, timeout=30).read().decode()
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#") and "{" not in line:
            name, value = line.rsplit(" ", 1)
            out[name] = float(value)
    return out


def connect(ws_url: str, key: str | None):
    headers = {"Authorization": f"Api-Key {key}"} if key else None
    ws = websockets.sync.client.connect(ws_url, additional_headers=headers, compression=None, max_size=None)
    meta = msgpack_numpy.unpackb(ws.recv())
    return ws, meta


def request(meta: dict, size: int, prompt: str) -> dict:
    rng = np.random.default_rng(0)
    obs = {}
    for key, spec in meta["observation_keys"].items():
        if spec["dtype"] == "str":
            obs[key] = prompt
        elif spec["dtype"] == "|u1":
            obs[key] = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
        elif spec["shape"] == [-1, -1]:
            obs[key] = np.full((size, size), 1.0, np.float32)
        else:
            raise SystemExit(f"no filler for {key}: {spec}")
    return obs


def ask(ws, obs: dict):
    ws.send(msgpack_numpy.packb(obs))
    reply = ws.recv()
    if isinstance(reply, str):
        return reply
    actions = msgpack_numpy.unpackb(reply)["actions"]
    if not np.isfinite(actions).all():
        raise SystemExit("a reply carried a non-finite action")
    return actions


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--api-key", default=None)
    ap.add_argument("--connections", type=int, default=16)
    ap.add_argument("--prompts", type=int, default=150)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    http = f"http://{args.host}:{args.port}"
    ws_url = f"ws://{args.host}:{args.port}"
    report = {}
    mib = lambda m: m["process_resident_memory_bytes"] / 2**20  # noqa: E731

    ws, meta = connect(ws_url, args.api_key)
    size = meta["image_size"]
    ask(ws, request(meta, size, "warm up"))
    base = metrics(http, args.api_key)
    report["rss_mib_start"] = mib(base)

    # 1. Lists of 16 M nils, from many connections at once.
    frame = b"\xdd" + (len_nils := (16 << 20) - 64).to_bytes(4, "big") + b"\xc0" * len_nils
    replies, times = [], []

    def nils():
        c, _ = connect(ws_url, args.api_key)
        t = time.perf_counter()
        c.send(frame)
        replies.append(c.recv())
        times.append(time.perf_counter() - t)
        c.close()

    peak = [mib(base)]
    stop = threading.Event()

    def watch():
        while not stop.is_set():
            peak.append(mib(metrics(http, args.api_key)))
            time.sleep(0.05)

    watcher = threading.Thread(target=watch)
    watcher.start()
    threads = [threading.Thread(target=nils) for _ in range(args.connections)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    watcher.join()
    assert all(isinstance(r, str) and "must be a msgpack map" in r for r in replies), replies[:1]
    report["nils"] = {
        "connections": args.connections, "frame_mib": len(frame) / 2**20,
        "reply_s_max": max(times), "rss_mib_peak": max(peak), "rss_mib_after": mib(metrics(http, args.api_key)),
        "reply": replies[0],
    }

    # 2. Distinct long prompts: at the limit they are cached within the cache's bytes; over it, refused.
    limit = 2048
    answered = refused = 0
    for i in range(args.prompts):
        text = f"{i:08d} " + "x" * (limit - 9)
        answered += not isinstance(ask(ws, request(meta, size, text)), str)
    for i in range(args.prompts):
        reply = ask(ws, request(meta, size, f"{i:08d} " + "y" * (4 << 20)))
        refused += isinstance(reply, str) and "at most 2048" in reply
    m = metrics(http, args.api_key)
    report["prompts"] = {
        "answered_at_limit": answered, "refused_4mib": refused,
        "prompt_cache_mib": m["gaussvla_prompt_cache_bytes"] / 2**20, "rss_mib_after": mib(m),
    }

    # 3. One pixel of 1e38 m.
    obs = request(meta, size, "corrupted depth")
    depth_key = next((k for k, s in meta["observation_keys"].items() if s["shape"] == [-1, -1]), None)
    if depth_key:
        obs[depth_key][3, 4] = np.float32(1e38)
        report["depth_1e38"] = ask(ws, obs)
    report["actions_still_served"] = isinstance(ask(ws, request(meta, size, "after the attacks")), np.ndarray)
    ws.close()
    m = metrics(http, args.api_key)
    report["rss_mib_end"] = mib(m)
    report["nonfinite_refused"] = m["gaussvla_nonfinite_actions_refused_total"]
    print(json.dumps(report, indent=2, default=str))
    if args.out:
        write_text_atomic(args.out, json.dumps(report, indent=2, default=str) + "\n")
    if not report["actions_still_served"]:
        sys.exit(1)


if __name__ == "__main__":
    main()
