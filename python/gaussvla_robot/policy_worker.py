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

    def __init__(self, connect, reconnect_s: float = 0.2, connect_timeout_s: float = 5.0):
        """`connect()` returns an object with `infer(obs) -> dict` and
        `get_server_metadata()` (openpi-client's `WebsocketClientPolicy`). A reconnection that
        takes longer than `connect_timeout_s` is reported as an error and left to finish on its
        own thread (openpi-client's connection has no timeout: it waits for a refusing server and
        for the metadata of a server that accepted and stalled); a later request takes it up,
        or starts another once it has taken three times as long."""
        self._connect = connect
        self._reconnect_s = reconnect_s
        self._connect_timeout_s = connect_timeout_s
        self._attempt = None  # (started, done event, result box) of the connection in progress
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

    def _reconnect(self):
        """(policy, its metadata) of a new connection, waiting at most the connect timeout for
        the attempt in progress (started here when there is none, or when the one there has
        taken three timeouts); raises TimeoutError when it is not done by then."""
        now = time.monotonic()
        if self._attempt is None or now - self._attempt[0] > 3 * self._connect_timeout_s:
            done, box = threading.Event(), {}

            def attempt():
                try:
                    policy = self._connect()
                    box["result"] = (policy, policy.get_server_metadata())
                    if self._stop.is_set():
                        self._close(policy)
                except Exception as e:  # given to the request that takes this attempt up
                    box["error"] = e
                done.set()

            threading.Thread(target=attempt, name="gaussvla-connect", daemon=True).start()
            self._attempt = (now, done, box)
        _, done, box = self._attempt
        if not done.wait(self._connect_timeout_s):
            raise TimeoutError(f"the server did not complete the connection within {self._connect_timeout_s:g} s")
        self._attempt = None
        if "error" in box:
            raise box["error"]
        return box["result"]

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                obs, step, sent = self._requests.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                if self._policy is None:
                    policy, metadata = self._reconnect()
                    changed = metadata_changes(self.metadata or {}, metadata or {})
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
