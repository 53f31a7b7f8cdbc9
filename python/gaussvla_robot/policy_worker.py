"""The connection to `gaussvla serve`, on a thread of its own, so that the control loop never
waits on the network: it posts observations and polls for chunks; a server that stalls, errs or
drops the connection only means no new chunk (the loop holds the arm)."""

import queue
import socket
import threading
import time

import numpy as np

# The metadata a reconnected server must share with the first one: the same policy, or the
# chunks would be of another robot, horizon or model (the names and the rate the client mapped
# its keys by and runs at included).
METADATA_KEYS = ("action_dim", "action_horizon", "checkpoint", "observation_keys", "action_names", "state_names",
                 "fps")


def metadata_changes(first: dict, now: dict) -> list:
    """The METADATA_KEYS whose values differ between `first` and `now` (where either has them)."""
    return [k for k in METADATA_KEYS if (k in first or k in now) and first.get(k) != now.get(k)]


class PolicyWorker:
    """Runs one request at a time through openpi-client; reconnects with backoff, and refuses a
    reconnected server whose metadata (METADATA_KEYS) differs from the first one's."""

    def __init__(self, connect, reconnect_s: float = 0.2):
        """`connect()` returns an object with `infer(obs) -> dict` and
        `get_server_metadata()` (openpi-client's `WebsocketClientPolicy`)."""
        self._connect = connect
        self._reconnect_s = reconnect_s
        self._requests = queue.Queue(maxsize=1)
        self._results = queue.Queue()
        self._policy = None
        self.errors = 0
        self.disconnects = 0
        self.metadata_mismatches = 0
        self.metadata = None
        self.last_error = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gaussvla-policy", daemon=True)
        self.in_flight = False

    def start(self) -> dict:
        """Connects (raising if the server cannot be reached) and returns its metadata."""
        self._policy = self._connect()
        metadata = self._policy.get_server_metadata()
        self.metadata = metadata
        self._thread.start()
        return metadata

    def request(self, obs: dict, step: int) -> None:
        """Asks for a chunk for `obs`, taken at control step `step`."""
        self.in_flight = True
        self._requests.put((obs, step, time.monotonic()))

    def poll(self):
        """(chunk, step, seconds) of a finished request, ("error", step, message), or None."""
        try:
            result = self._results.get_nowait()
        except queue.Empty:
            return None
        self.in_flight = False
        return result

    def abandon(self) -> None:
        """Gives up on the request in flight (a server that stopped answering): closes the
        connection under it, so that the next request reconnects. openpi-client's `infer` has no
        timeout of its own."""
        ws = getattr(self._policy, "_ws", None)
        if ws is None:
            return
        # Not ws.close(): its closing handshake waits on the very server that stopped answering.
        sock = getattr(ws, "socket", None)
        try:
            if sock is not None:
                sock.shutdown(socket.SHUT_RDWR)
            else:
                threading.Thread(target=ws.close, daemon=True).start()
        except OSError:
            pass

    @staticmethod
    def _close(policy) -> None:
        ws = getattr(policy, "_ws", None)
        sock = getattr(ws, "socket", None)
        try:
            if sock is not None:
                sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass

    def stop(self) -> None:
        self._stop.set()
        self.abandon()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                obs, step, sent = self._requests.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                if self._policy is None:
                    policy = self._connect()
                    changed = metadata_changes(self.metadata or {}, policy.get_server_metadata() or {})
                    if changed:
                        self.metadata_mismatches += 1
                        self.last_error = (f"the reconnected server is not the one started with: its {', '.join(changed)} "
                                           "changed; refusing its chunks")
                        self._close(policy)
                        self._results.put(("error", step, self.last_error))
                        self._stop.wait(self._reconnect_s)
                        continue
                    self._policy = policy
                reply = self._policy.infer(obs)
                self._results.put((np.asarray(reply["actions"], dtype=np.float64), step, time.monotonic() - sent))
            except RuntimeError as e:  # the server's error text frame
                self.errors += 1
                self.last_error = str(e)
                self._results.put(("error", step, str(e)))
            except Exception as e:  # connection refused, closed, reset …
                self.disconnects += 1
                self.last_error = f"{type(e).__name__}: {e}"
                self._policy = None
                self._results.put(("error", step, self.last_error))
                self._stop.wait(self._reconnect_s)
