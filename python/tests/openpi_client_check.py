"""Drives a running `gaussvla serve` with the unmodified openpi-client from PyPI.

Builds a request from the server's metadata (every key it lists, filled with a fixed pattern),
checks the reply's shape and timing, that bad requests raise the server's error text on the
client while the connection stays usable, that integer depth is accepted and corrupted depth
refused, and, with --api-key, that a client without the key is refused. Prints one JSON line: the
first reply's actions, which the Rust test compares with in-process inference.

    python python/tests/openpi_client_check.py --port 8000 [--api-key KEY]
"""

import argparse
import json
import sys

import numpy as np
from openpi_client import websocket_client_policy


def pattern_image(size: int) -> np.ndarray:
    y, x, c = np.meshgrid(np.arange(size), np.arange(size), np.arange(3), indexing="ij")
    return ((x * 7 + y * 13 + c * 51) % 256).astype(np.uint8)


def pattern_depth(size: int) -> np.ndarray:
    y, x = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    return (0.5 + 0.01 * ((x + y) % 50)).astype(np.float32)


def request(metadata: dict, size: int, prompt: str) -> dict:
    obs = {}
    for key, spec in metadata["observation_keys"].items():
        if spec["dtype"] == "str":
            obs[key] = prompt
        elif spec["dtype"] == "|u1" and spec["shape"] == [-1, -1, 3]:
            obs[key] = pattern_image(size)
        elif spec["dtype"] == "<f4" and spec["shape"] == [-1, -1]:
            obs[key] = pattern_depth(size)
        else:
            raise SystemExit(f"no pattern for key {key}: {spec}")
    return obs


def expect_error(policy, obs: dict, text: str) -> None:
    try:
        policy.infer(obs)
    except RuntimeError as e:  # openpi-client raises the server's text frame
        assert text in str(e), f"expected {text!r} in {e}"
        return
    raise AssertionError(f"a bad request ({text}) was answered")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--prompt", default="follow the square")
    ap.add_argument("--api-key", default=None, help="the server's key (openpi-client's api_key)")
    args = ap.parse_args()

    if args.api_key is not None:
        # openpi-client retries a refused handshake forever; one raw attempt shows the refusal.
        import websockets.sync.client

        for headers in (None, {"Authorization": "Api-Key wrong"}):
            try:
                websockets.sync.client.connect(f"ws://{args.host}:{args.port}", additional_headers=headers).close()
            except websockets.exceptions.InvalidStatus as e:
                assert e.response.status_code == 401, e.response.status_code
            else:
                raise AssertionError(f"a client with headers {headers} was let in without the API key")

    policy = websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port, api_key=args.api_key)
    meta = policy.get_server_metadata()
    assert meta["server"] == "gaussvla", meta
    h, d = meta["action_horizon"], meta["action_dim"]

    obs = request(meta, args.image_size, args.prompt)
    first = policy.infer(obs)
    actions = first["actions"]
    assert isinstance(actions, np.ndarray) and actions.dtype == np.float32, type(actions)
    assert actions.shape == (h, d), actions.shape
    assert np.isfinite(actions).all()
    assert first["server_timing"]["infer_ms"] > 0

    # Bad requests: the error reaches the client, and the connection keeps working.
    image_key = next(k for k, s in meta["observation_keys"].items() if s["dtype"] == "|u1")
    depth_key = next((k for k, s in meta["observation_keys"].items() if s["shape"] == [-1, -1]), None)
    expect_error(policy, {k: v for k, v in obs.items() if k != image_key}, f"has no `{image_key}`")
    expect_error(policy, {**obs, image_key: obs[image_key].astype(np.float32)}, "expected an RGB image")
    expect_error(policy, {**obs, image_key: obs[image_key][:, :, :2].copy()}, "expected an RGB image")
    if depth_key is not None:
        expect_error(policy, {**obs, depth_key: obs[depth_key][:-1]}, "depth is")
        # NaN and 0 mark pixels without a measurement; a map with none at all is refused.
        holes = np.zeros_like(obs[depth_key])
        holes[0, 0] = np.nan
        expect_error(policy, {**obs, depth_key: holes}, "no valid pixel")
        # One flipped exponent bit makes a distance of about 1e38 m: refused, never answered.
        corrupt = obs[depth_key].copy()
        corrupt[3, 4] = np.float32(1e38)
        expect_error(policy, {**obs, depth_key: corrupt}, "depth must be within 0")
        millimetres = np.round(obs[depth_key] * 1000).astype(np.uint16)
        again = policy.infer({**obs, depth_key: millimetres})
        assert again["actions"].shape == (h, d)
        assert "prev_total_ms" in again["server_timing"], again["server_timing"]

    print(json.dumps({"actions": actions.tolist(), "metadata": {k: meta[k] for k in ("action_horizon", "action_dim")}}))


if __name__ == "__main__":
    try:
        main()
    except AssertionError as e:
        print(f"check failed: {e}", file=sys.stderr)
        raise
