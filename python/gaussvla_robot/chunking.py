"""Which action to execute at each control step, from the chunks the policy returns.

- `sync` (LeRobot's and openpi's default): execute the first `k` of the H actions of a chunk,
  then ask for the next one; the arm holds while it is computed.
- `async`: ask for the next chunk when `k` actions of the current one are left, keep executing
  while it is computed, and on its arrival blend the two over their overlap.

Blending: the new chunk starts at the step its observation was taken, so its first `d` actions
(d = steps the request took) are already in the past and dropped; the rest overlaps the old
chunk's remaining actions, and over that overlap of L steps the command moves linearly from the
old plan to the new one, a_i = (1 − w_i)·old_i + w_i·new_i with w_i = (i + 1)/(L + 1). Why this
one: switching outright jumps by however much the two plans disagree at the switch (the policy
samples each chunk from fresh noise); a crossfade is continuous at both ends, each blended
action is a convex combination of two plans (so it stays inside the joint limits both respect),
and it needs nothing from the model. ACT's temporal ensembling averages every chunk covering a
step with exponential weights, which needs a request per step; real-time chunking (inpainting
the new chunk against the old) needs the sampler's cooperation — a later step for the server.
"""

from collections import deque

import numpy as np


class ChunkSchedule:
    def __init__(self, mode: str, execute: int, horizon: int, blend: bool = True):
        if mode not in ("sync", "async"):
            raise ValueError(f"mode must be sync or async, not {mode!r}")
        if not 1 <= execute <= horizon:
            raise ValueError(f"actions executed per chunk must be 1 … {horizon}, not {execute}")
        self.mode, self.execute, self.horizon, self.blend = mode, execute, horizon, blend
        self.queue = deque()
        self.stale_dropped = 0
        self.blended = 0

    def wants_request(self) -> bool:
        """Whether a new chunk should be asked for now (none being in flight)."""
        if self.mode == "sync":
            return not self.queue
        return len(self.queue) <= self.execute

    def next_action(self):
        """The action of this step, or None (hold)."""
        return self.queue.popleft() if self.queue else None

    def clear(self) -> None:
        self.queue.clear()

    def receive(self, chunk: np.ndarray, delay_steps: int) -> bool:
        """Takes a chunk whose observation was taken `delay_steps` steps ago; False when it
        arrived too late to use (all of it in the past)."""
        chunk = np.asarray(chunk, dtype=np.float64)
        if self.mode == "sync":
            # The arm held still while the chunk was computed: it starts now.
            self.queue = deque(chunk[: self.execute])
            return True
        fresh = chunk[delay_steps:]
        if len(fresh) == 0:
            self.stale_dropped += 1
            return False
        old = list(self.queue)
        overlap = min(len(old), len(fresh)) if self.blend else 0
        blended = [
            (1 - (i + 1) / (overlap + 1)) * old[i] + (i + 1) / (overlap + 1) * fresh[i] for i in range(overlap)
        ]
        self.blended += overlap
        self.queue = deque(blended + list(fresh[overlap:]))
        return True
