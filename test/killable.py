"""A stand-in for the ground truth that can be killed: the studies' resume tests share it."""

from __future__ import annotations


class Killed(RuntimeError):
    """The stand-in for SIGKILL inside a run."""


class Killable:
    """Counts the designs it evaluates; raises Killed once more than ``kill_after`` are asked.

    Subclasses define ``energy(task, designs)`` and call :meth:`count` first.
    """

    def __init__(self, kill_after: int | None = None):
        """Count from 0 (``kill_after`` None: never killed)."""
        self.calls, self.kill_after = 0, kill_after

    def count(self, n: int) -> None:
        """Count ``n`` designs, or raise Killed if they would pass ``kill_after``."""
        if self.kill_after is not None and self.calls + n > self.kill_after:
            raise Killed(f'killed after {self.calls} calls')
        self.calls += n
