"""What the explorer shows for one Settings, computed with the public analyses and nothing else:
rsjax.settle for the statistics, the slowest trajectory's stored states (kept by the batch, or
for large counts rerun alone with the batch's step and parameter path: the same trajectory), and
rsjax.floquet for the local rate (kept per (k_u, k_v, M, T): moving eps, the radius or the count
does not recompute it)."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import time

import numpy as np

from .._floquet import Floquet, floquet
from .._options import Options
from .._params import params as make_params
from .._settle import Settle, settle
from .._solution import Solution
from ._settings import Settings

# stored states of the slowest trajectory: two to three a pixel of its panels, and eighteen a period
# at the paper's T over a 600 s horizon
POINTS = 1200
# the most draws whose states the batch keeps (POINTS x 5 floats each, 12 MB at 256); above, the
# slowest is rerun alone
STORE_ALL = 256


@dataclasses.dataclass(frozen=True)
class Answer:
    """settings; settle: its rsjax.Settle; slowest: the trajectory of T_estimate as a one-trajectory
    Solution with stored states (None where no trajectory converged); floquet: the rsjax.Floquet at
    (k_u, k_v, M, T); seconds: the wall time of each stage (floquet: what was left to wait for
    once the trajectories were done)."""

    settings: Settings
    settle: Settle
    slowest: Solution | None
    floquet: Floquet
    seconds: dict

    def numbers(self) -> dict:
        """The displayed numbers, NaN where there is none (never a made-up value)."""
        q = self.settle.quantiles

        def value(key):
            v = q[key]["value"]
            return float("nan") if v is None else float(v)

        worst = self.settle.T_estimate
        return {
            "median": value("0.5"),
            "q90": value("0.9"),
            "worst": float("nan") if worst is None else float(worst),
            "worst_near_miss": bool(self.settle.worst_near_miss),
            "rho": float(np.asarray(self.floquet.spectral_radius)),
            "efold": float(np.asarray(self.floquet.efold_time)),
            "not_converged": float(self.settle.not_converged_fraction + self.settle.failed_fraction),
            "near_misses": int(self.settle.near_miss),
        }


class Computer:
    """Answers for Settings, keeping the Floquet results already computed (a future each: the rate
    of new gains is computed on a thread of its own while the batch runs, which leaves the cores
    idle between its kernel calls)."""

    def __init__(self):
        self._floquet: dict = {}
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="rsjax-floquet")

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)

    def floquet(self, s: Settings) -> concurrent.futures.Future:
        if s.gains not in self._floquet:
            # strict=False: where rho does not settle it is NaN, shown as no number, and the
            # hitting times are still answered
            self._floquet[s.gains] = self._pool.submit(floquet, make_params(*s.gains), strict=False)
        return self._floquet[s.gains]

    def __call__(self, s: Settings, superseded=lambda: False) -> Answer | None:
        """The Answer for ``s``; None as soon as ``superseded()`` says a newer move came in (checked
        between stages: a stage that started runs to its end)."""
        p = make_params(*s.gains)
        t0 = time.perf_counter()
        rate = self.floquet(s)
        # states kept every `every` steps: a count that follows from tf and dt alone, since it is
        # static in the engine (one from the hitting time would compile on every move)
        every = max(1, int(np.ceil(s.tf / s.dt / POINTS)))
        # up to STORE_ALL draws the batch keeps every trajectory's states, and the slowest is read
        # off it: the storing kernel costs less than the plain one and a rerun, which pays the
        # per-step cost of the whole horizon again for one lane. Storing changes no result.
        keep = s.count <= STORE_ALL
        st = settle(
            s.eps,
            s.radius,
            count=s.count,
            seed=s.seed,
            measure=s.measure,
            params=p,
            tf=s.tf,
            dt=s.dt,
            verify=False,
            options=Options(records=False, store_every=every if keep else 0),
        )
        t1 = time.perf_counter()
        if superseded():
            return None
        slowest = None
        if st.worst_x0 is not None:
            # read off the batch where it kept the states, else rerun alone with the batch's step
            # and parameter path (Solution.with_trajectory does either): the batch's trajectory
            worst = int(np.argmax(np.where(st.solution.converged, st.hitting_times, -np.inf)))
            slowest = st.solution.with_trajectory(worst, points=POINTS)
        t2 = time.perf_counter()
        if superseded():
            return None
        f = rate.result()  # a failure is raised here, as if computed in line
        t3 = time.perf_counter()
        return Answer(s, st, slowest, f, {"settle": t1 - t0, "slowest": t2 - t1, "floquet": t3 - t2})
