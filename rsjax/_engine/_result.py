"""EngineResult: what every stepper of the engine returns, per lane, in input order. Solution reads
it by attribute; the certificate (rsjax._engine._certify) makes new ones from it, never edits one."""

from __future__ import annotations

import dataclasses

import numpy as np

from .._status import Status


@dataclasses.dataclass(frozen=True, eq=False)
class EngineResult:
    """Per-lane results of a run; the lane axis is the last axis of every array.

    state (5, n): where each lane stopped (at its entry into the ball, at its horizon, or its last
    good state where it failed). status: Status codes (RUNNING where the horizon came first).
    t_event: the entry time (0 where the lane started inside the ball), the failure time, NaN
    where neither. entry_n2: the lowest |x^|^2 of the entering dip (NaN unless converged).
    prior_n2: the lowest earlier minimum of |x^|^2 measured near eps (+inf where none).
    n2max, peak_u, peak_v, effort: the records (NaN where they were not kept). periods (K, n):
    |x^(kT)|. store (S, 5, n): the states kept every store_every steps (fixed step only).
    horizon: each lane's last instant. step: each lane's step (the fixed grid's, or the largest
    the adaptive path accepted). steps: the steps each lane took. w_used: the lane took a
    Rosenbrock-W step (its error is then of order 3). unverified: the certificate could not vouch
    for the lane (Solution reports it as near_miss).
    """

    state: np.ndarray
    status: np.ndarray
    t_event: np.ndarray
    entry_n2: np.ndarray
    prior_n2: np.ndarray
    n2max: np.ndarray
    peak_u: np.ndarray
    peak_v: np.ndarray
    effort: np.ndarray
    periods: np.ndarray
    store: np.ndarray
    horizon: np.ndarray
    step: np.ndarray
    steps: np.ndarray
    w_used: np.ndarray
    unverified: np.ndarray

    @classmethod
    def of(cls, records: bool, **fields) -> EngineResult:
        """A run's result: every field as float64 but the integer and boolean ones, the records NaN
        where they were not kept (never numbers), no W step and nothing unverified unless given."""
        n = fields["status"].shape[0]
        fields.setdefault("w_used", np.zeros(n, bool))
        fields.setdefault("unverified", np.zeros(n, bool))
        for name in RECORDS:
            fields[name] = np.array(fields[name], np.float64) if records else np.full(n, np.nan)
        return cls(**fields)

    @property
    def n(self) -> int:
        return int(self.status.shape[0])

    @property
    def converged(self) -> np.ndarray:
        return self.status == Status.CONVERGED

    @property
    def hitting_time(self) -> np.ndarray:
        """The entry time where a lane converged, NaN elsewhere."""
        return np.where(self.converged, self.t_event, np.nan)

    def take(self, idx) -> EngineResult:
        """The lanes ``idx`` (an index array or a mask), as a result of their own."""
        return EngineResult(**{f: getattr(self, f)[..., idx] for f in _FIELDS})

    def with_lanes(self, idx, other: EngineResult, keep_store: bool = False) -> EngineResult:
        """A new result: this one with the lanes ``idx`` replaced by ``other``'s (``keep_store``:
        the stored states stay this one's, as a rerun's step differs from the one asked for)."""

        def put(name):
            a = getattr(self, name)
            if keep_store and name == "store":
                return a
            out = a.copy()
            out[..., idx] = getattr(other, name)
            return out

        return EngineResult(**{f: put(f) for f in _FIELDS})

    def flagged(self, unverified: np.ndarray) -> EngineResult:
        """A new result with the certificate's verdict."""
        return dataclasses.replace(self, unverified=np.asarray(unverified, bool))

    @classmethod
    def concat(cls, parts: list[EngineResult]) -> EngineResult:
        """The lanes of several results, in order."""
        return cls(**{f: np.concatenate([getattr(p, f) for p in parts], axis=-1) for f in _FIELDS})


_FIELDS = tuple(f.name for f in dataclasses.fields(EngineResult))
RECORDS = ("n2max", "peak_u", "peak_v", "effort")
