"""Watchdogs of the real cell (used inside the link child process, see `connection`).

`ExecutiveWatchdog` trips when the executive has not been heard from for longer than its limit
while the robot moves: the child then stops the arm. `KickTimer` paces the kicks of the
controller-side RTDE watchdog, which stops the program when the child itself goes quiet.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ExecutiveWatchdog:
    """Trips once when `limit_s` passes without `heard()` while the robot moves."""

    limit_s: float
    last_heard_s: float = 0.0
    tripped: str | None = None

    def heard(self, now_s: float) -> None:
        """The executive spoke (any request counts)."""
        self.last_heard_s = now_s

    def check(self, now_s: float, moving: bool) -> str | None:
        """The reason to stop the robot, the first time the limit is passed while moving."""
        silent_s = now_s - self.last_heard_s
        if self.tripped is None and moving and silent_s > self.limit_s:
            self.tripped = (f"watchdog: the executive did not poll the robot for {silent_s:.2f} s "
                            f"(watchdog_s {self.limit_s:g} s); robot stopped")
            return self.tripped
        return None

    def reset(self) -> None:
        """A new motion starts: forget a past trip."""
        self.tripped = None


@dataclass
class KickTimer:
    """True from `due()` once per `period_s`."""

    period_s: float
    last_s: float = float("-inf")

    def due(self, now_s: float) -> bool:
        """Whether a kick is due now (and count it as done)."""
        if now_s - self.last_s >= self.period_s:
            self.last_s = now_s
            return True
        return False
