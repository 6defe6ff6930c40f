"""A connection's frame budget: frames beyond a rate are dropped and counted, and the reader waits.

A client that floods its socket (valid joystick messages or junk) must not take another session's
control time. The server reads each socket in its own task, and aiohttp hands over frames that are
already buffered without yielding to the event loop, so a flooded socket would hold the loop: the
other sessions' control tasks would run late or not at all. Two measures keep the service fair:

- every frame read is followed by a yield (``asyncio.sleep(0)``), so the loop serves every
  session's timers between two frames of one socket;
- each connection has a token bucket of ``rate`` frames per second (``burst`` at once). A frame
  beyond it is dropped unparsed and counted, and the socket is not read again until the bucket
  would admit one: the rest of a flood waits in the flooding client's own TCP buffers, where it
  costs this server nothing. The page sends at most 1 joystick message per 20 ms, well within the
  default of 100 per second.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass
class FrameBudget:
    """Token bucket of one connection's frames.

    Args:
      rate: frames admitted per second on average (> 0).
      burst: frames admitted at once after a quiet spell (>= 1).
      now: the clock's current time [s] (the event loop's ``time()``).
    """

    rate: float
    burst: int
    now: float
    dropped: int = 0
    admitted: int = 0

    def __post_init__(self):
        if not (isinstance(self.rate, (int, float)) and self.rate > 0 and self.rate == self.rate):
            raise ValueError(f"rate = {self.rate!r}: expected frames per second > 0")
        if not (isinstance(self.burst, int) and self.burst >= 1):
            raise ValueError(f"burst = {self.burst!r}: expected an integer >= 1")
        self._tokens = float(self.burst)
        self._t = float(self.now)

    def _refill(self, now: float) -> None:
        self._tokens = min(float(self.burst), self._tokens + max(now - self._t, 0.0) * self.rate)
        self._t = max(now, self._t)

    def admit(self, now: float) -> bool:
        """Whether a frame arriving at ``now`` is within the budget (if not, it is counted as dropped)."""
        self._refill(now)
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            self.admitted += 1
            return True
        self.dropped += 1
        return False

    def wait(self, now: float) -> float:
        """Seconds from ``now`` until a frame would be admitted (0 if one would be now)."""
        self._refill(now)
        return max(1.0 - self._tokens, 0.0) / self.rate
