"""How a trajectory ended: one enumeration, used by the engine, results, stores and datasets."""

from __future__ import annotations

import enum


class Status(enum.IntEnum):
    """A trajectory's status, stored as its integer value (int8 in arrays and datasets).

    RUNNING is the engine's state while a trajectory is being integrated; it never appears in a
    result (a trajectory still running at the horizon is NOT_CONVERGED). A sweep store holds
    RUNNING (0) for trajectories it has not computed yet. Each member carries its ``message``.
    """

    message: str

    def __new__(cls, value: int, message: str):
        member = int.__new__(cls, value)
        member._value_ = value
        member.message = message
        return member

    RUNNING = 0, "not computed yet"
    CONVERGED = 1, "entered the eps-ball before the horizon"
    FAILED = (
        2,
        (
            "the state became non-finite, or V rose above V(0) (a numerical failure: "
            "Theorem 1 makes V non-increasing)"
        ),
    )
    NOT_CONVERGED = 3, "reached the horizon outside the eps-ball"

    @property
    def label(self) -> str:
        """The status's name as results and datasets spell it: "converged", "not_converged"..."""
        return self.name.lower()


# the statuses a finished result can hold, in the order datasets list them (flag_values)
FINAL = (Status.CONVERGED, Status.FAILED, Status.NOT_CONVERGED)
