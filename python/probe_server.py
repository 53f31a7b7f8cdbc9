#!/usr/bin/env python3
"""Checks a gaussvla policy server without a simulator (needs only the client-only install,
`./setup.sh --client-only`): connects with openpi's WebsocketClientPolicy, prints the server
metadata, sends --requests synthetic observations shaped as eval_metaworld.py sends them
(random RGB, a constant depth in metres, a zero state, a prompt), checks each reply's action
chunk (float32 (H, action_dim), finite) and prints the latency. Exits with 1 on a bad reply.

Example:
    python probe_server.py --port 8000 --requests 20
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from gaussvla_sim.client import action_chunk, close, connect, jsonable, server_infer_ms
from gaussvla_sim.observation import build_observation, clip_depth


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--host", default="127.0.0.1", help="policy server host (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="policy server port (default 8000)")
    p.add_argument("--wait-s", type=float, default=60.0, help="keep trying to connect this long (default 60 s)")
    p.add_argument("--requests", type=int, default=5, help="observations to send (default 5)")
    p.add_argument("--cameras", default="corner2,corner", help="comma-separated cameras (default corner2,corner)")
    p.add_argument("--image-size", type=int, default=96, help="side of the square images (default 96)")
    p.add_argument("--state-dim", type=int, default=4, help="length of observation.state (default 4)")
    p.add_argument("--action-dim", type=int, default=4, help="expected action width (default 4)")
    p.add_argument("--prompt", default="Reach a goal position", help="the prompt sent")
    args = p.parse_args(argv)

    client = connect(args.host, args.port, args.wait_s)
    print(f"server metadata: {json.dumps(jsonable(client.get_server_metadata()))}")
    rng = np.random.default_rng(0)
    cameras = [c.strip() for c in args.cameras.split(",") if c.strip()]
    size = args.image_size
    latencies = []
    for i in range(args.requests):
        rgb = {c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in cameras}
        depth = {c: clip_depth(np.full((size, size), 1.2)) for c in cameras}
        obs = build_observation(rgb, depth, np.zeros(args.state_dim, np.float32), args.prompt)
        start = time.perf_counter()
        try:
            response = client.infer(obs)  # raises RuntimeError on a server error (text frame)
            latencies.append(time.perf_counter() - start)
            actions = action_chunk(response, args.action_dim)
        except RuntimeError as e:
            print(f"request {i}: bad reply: {e}", file=sys.stderr)
            return 1
        server_ms = server_infer_ms(response)
        print(f"request {i}: actions {actions.shape} in [{actions.min():.3f}, {actions.max():.3f}], "
              f"{1e3 * latencies[-1]:.1f} ms" + (f" (server {server_ms:.1f} ms)" if server_ms is not None else ""))
    close(client)
    lat = 1e3 * np.asarray(latencies)
    print(f"ok: {len(lat)} requests, latency mean {lat.mean():.1f} ms, max {lat.max():.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
