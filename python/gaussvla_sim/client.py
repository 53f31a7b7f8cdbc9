"""The policy-server side of evaluation, over openpi's websocket protocol with the unmodified
`openpi_client.websocket_client_policy.WebsocketClientPolicy`: connecting (retrying while the
server starts) and closing, checking the action chunk of a reply, and server metadata as JSON. Needs only
the client-only install (numpy, openpi-client)."""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy


def connect(host: str, port: int, wait_s: float) -> WebsocketClientPolicy:
    """The websocket client, retrying every 2 s for up to `wait_s` while the server is not up."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return WebsocketClientPolicy(host, port)
        except OSError as e:
            if time.monotonic() > deadline:
                raise SystemExit(f"no policy server at {host}:{port} after {wait_s:.0f} s: {e}")
            print(f"waiting for the policy server at {host}:{port} ({e})", flush=True)
            time.sleep(2.0)


def close(client: WebsocketClientPolicy) -> None:
    """Closes the connection with a closing handshake (openpi-client 0.1.2 has no close(); its
    connection is `_ws`), so that the server does not log a dropped connection."""
    connection = getattr(client, "_ws", None)
    if connection is not None:
        connection.close()


def action_chunk(response: dict, action_dim: int) -> np.ndarray:
    """The (H, action_dim) float32 action chunk of a server reply, checked (a single action
    (action_dim,) counts as a chunk of one)."""
    if "actions" not in response:
        raise RuntimeError(f"server reply has no `actions` (keys: {sorted(map(str, response))})")
    actions = np.asarray(response["actions"], dtype=np.float32)
    if actions.ndim == 1:
        actions = actions[None]
    if actions.ndim != 2 or actions.shape[0] < 1 or actions.shape[1] != action_dim:
        raise RuntimeError(f"server actions have shape {actions.shape}, expected (H, {action_dim})")
    if not np.isfinite(actions).all():
        raise RuntimeError("server actions are not all finite")
    return actions


def server_infer_ms(response: dict) -> float | None:
    """The server's own inference time, when it reports one (openpi's `server_timing`)."""
    timing = response.get("server_timing")
    if isinstance(timing, dict) and "infer_ms" in timing:
        return float(timing["infer_ms"])
    return None


def jsonable(value):
    """Server metadata (msgpack: maybe bytes keys, numpy values) as JSON-safe values."""
    if isinstance(value, dict):
        return {(k.decode() if isinstance(k, bytes) else str(k)): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        return value.decode(errors="replace")
    return value


def closed_loop(obs: Any, request_of: Callable[[Any], dict], infer: Callable[[dict, Any], dict],
                step: Callable[[np.ndarray], tuple[Any, bool]], action_dim: int, max_steps: int,
                replan_every: int, frame_of: Callable[[dict, Any], np.ndarray] | None = None) -> tuple[Any, dict]:
    """One closed-loop episode from the simulator state `obs`: `request_of(obs)` builds a
    request, `infer(request, obs)` answers it with an action chunk, and the first `replan_every`
    actions are executed through `step(action) -> (obs, success)`, until success or `max_steps`.
    With `frame_of(request, obs)` each request adds a GIF frame that lasts the steps executed.
    Returns the last `obs` and {success, steps, latencies (s), server_ms, frames}."""
    steps, success = 0, False
    latencies, server_ms, frames = [], [], []
    while steps < max_steps and not success:
        request = request_of(obs)
        start = time.perf_counter()
        reply = infer(request, obs)
        latencies.append(time.perf_counter() - start)
        if (ms := server_infer_ms(reply)) is not None:
            server_ms.append(ms)
        executed = 0
        for action in action_chunk(reply, action_dim)[:replan_every]:
            obs, success = step(action)
            steps += 1
            executed += 1
            if success or steps >= max_steps:
                break
        if frame_of is not None:
            frames.append((frame_of(request, obs), executed))
    return obs, {"success": success, "steps": steps, "latencies": latencies, "server_ms": server_ms, "frames": frames}
