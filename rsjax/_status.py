"""How a trajectory ended: one enumeration, used by the engine, results, stores and datasets."""

from __future__ import annotations

import enum


class Status(enum.IntEnum):
    """A trajectory's status, stored as its integer value (int8 in arrays and datasets).

    RUNNING is the engine's state while a trajectory is being integrated; it never appears in a
    result (a trajectory still running at the horizon is NOT_CONVERGED). A sweep store holds
    RUNNING (0) for trajectories it has not computed yet.
    """

    RUNNING = 0
    CONVERGED = 1
    FAILED = 2
    NOT_CONVERGED = 3

    @property
    def label(self) -> str:
        """The status's name as results and datasets spell it: "converged", "not_converged"..."""
        return self.name.lower()

    @property
    def message(self) -> str:
        return MESSAGES[self]


MESSAGES = {
    Status.RUNNING: "not computed yet",
    Status.CONVERGED: "entered the eps-ball before the horizon",
    Status.NOT_CONVERGED: "reached the horizon outside the eps-ball",
    Status.FAILED: "the state became non-finite, or V rose above V(0) (a numerical failure: "
                   "Theorem 1 makes V non-increasing)",
}

# the statuses a finished result can hold, in the order datasets list them (flag_values)
FINAL = (Status.CONVERGED, Status.FAILED, Status.NOT_CONVERGED)
