"""The policy-server side of evaluation, over openpi's websocket protocol with the unmodified
`openpi_client.websocket_client_policy.WebsocketClientPolicy`: connecting (retrying while the
server starts) and closing, checking the action chunk of a reply, and server metadata as JSON. Needs only
the client-only install (numpy, openpi-client)."""

from __future__ import annotations

import time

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
