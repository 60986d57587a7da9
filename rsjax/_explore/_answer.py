"""What the explorer shows for one Settings, computed with the public analyses and nothing else:
rsjax.settle for the statistics, the slowest trajectory's stored states (kept by the batch, or
for large counts rerun alone with the batch's step and parameter path: the same trajectory), and
rsjax.floquet for the local rate (kept per (k_u, k_v, M, T): moving eps, the radius or the count
does not recompute it)."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import time

import numpy as np

from .._floquet import Floquet, floquet
from .._ics import sample_ics
from .._options import Options
from .._params import params as make_params
from .._params import steps_per_period
from .._precision import scoped
from .._settle import Settle, from_solutions
from .._simulate import simulate
from .._solution import Solution
from ._settings import SLIDERS, Settings

# stored states of the slowest trajectory: two to three a pixel of its panels, and eighteen a period
# at the paper's T over a 600 s horizon
POINTS = 1200
# the most draws whose states the batch keeps (POINTS x 5 floats each, 12 MB at 256); above, the
# slowest is rerun alone
STORE_ALL = 256


@dataclasses.dataclass(frozen=True)
class Answer:
    """settings; settle: its rsjax.Settle; slowest: the slowest trajectory as a one-trajectory
    Solution with stored states: where some draws had not entered the ball by tf, one of those (the
    farthest from it at tf; ``slowest_converged`` False), else the trajectory of T_estimate (None
    where there is neither); floquet: the rsjax.Floquet at (k_u, k_v, M, T); seconds: the wall time
    of each stage (floquet: what was left to wait for once the trajectories were done)."""

    settings: Settings
    settle: Settle
    slowest: Solution | None
    floquet: Floquet | None  # None in a provisional answer whose rate is not computed yet
    seconds: dict
    slowest_converged: bool = True
    provisional: bool = False  # from the first slice of the draws only; the full answer follows

    def numbers(self) -> dict:
        """The displayed numbers, NaN where there is none (never a made-up value)."""
        q = self.settle.quantiles

        def value(key):
            v = q[key]["value"]
            return float("nan") if v is None else float(v)

        worst = self.settle.T_estimate
        if self.settle.beyond_tf > 0:  # T(eps, r) > tf: no finite number is the worst case
            worst = float("inf")
        return {
            "median": value("0.5"),
            "q90": value("0.9"),
            "worst": float("nan") if worst is None else float(worst),
            "tf": float(self.settle.tf),
            "beyond_tf": float(self.settle.beyond_tf),
            "worst_near_miss": bool(self.settle.worst_near_miss),
            "rho": float("nan") if self.floquet is None else float(np.asarray(self.floquet.spectral_radius)),
            "efold": float("nan") if self.floquet is None else float(np.asarray(self.floquet.efold_time)),
            "not_converged": float(self.settle.not_converged_fraction + self.settle.failed_fraction),
            "near_misses": int(self.settle.near_miss),
        }


def _steps(tf: float, dt: float, T: float) -> int:
    """The steps of a batch at T (rsjax.simulate's count: the shared steps per period at dt)."""
    return int(math.ceil(tf * steps_per_period(T, dt) / T))


@dataclasses.dataclass(frozen=True)
class Storing:
    """How the explorer keeps the slowest trajectory's states: every ``every``-th step, ``n_store``
    states. Both are static in the engine (a new value compiles), so they are chosen once for the
    whole T slider: its values give a batch 60000 or 60001 steps at the default tf and dt (the
    shared steps per period round T / dt up to even), so ``every`` is the first stride at or above
    tf / dt / POINTS for which all of them keep the same number of states."""

    every: int
    n_store: int

    @classmethod
    def for_range(cls, tf: float, dt: float, Ts=()) -> Storing:
        steps = {_steps(tf, dt, T) for T in SLIDERS["T"].values(Ts)}
        every = max(1, math.ceil(tf / dt / POINTS))
        while len({math.ceil(n / every) for n in steps}) > 1:
            every += 1
        return cls(every, math.ceil(max(steps) / every))

    def points(self, s: Settings) -> int:
        """The ``points`` for Solution.with_trajectory that gives back this ``every`` (it strides by
        ceil(steps / points))."""
        return math.ceil(s.tf * steps_per_period(s.T, s.dt) / s.T / self.every)


class Computer:
    """Answers for Settings, keeping the Floquet results already computed (a future each: the rate
    of new gains is computed on a thread of its own while the batch runs, which leaves the cores
    idle between its kernel calls)."""

    def __init__(self, first: Settings):
        self._floquet: dict = {}
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="rsjax-floquet")
        # fixed for the explorer's life: tf and dt are not sliders, T's values are
        self.storing = Storing.for_range(first.tf, first.dt, (first.T,))

    @scoped  # on the explorer's own threads: float64 there too (rsjax._precision)
    def warm(self) -> int:
        """Build every engine kernel a move can need (rsjax._explore._warmup); returns how many."""
        import jax

        from . import _warmup

        n_dev = len(jax.devices())
        kernels = _warmup.needed(self.storing.every, self.storing.n_store, n_dev, STORE_ALL)
        return _warmup.build_all(kernels, n_dev)

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)

    def floquet(self, s: Settings) -> concurrent.futures.Future:
        if s.gains not in self._floquet:
            # strict=False: where rho does not settle it is NaN, shown as no number, and the
            # hitting times are still answered
            self._floquet[s.gains] = self._pool.submit(
                _timed, scoped(floquet), make_params(*s.gains), strict=False
            )
        return self._floquet[s.gains]

    @scoped
    def __call__(self, s: Settings, superseded=lambda: False, provisional=None) -> Answer | None:
        """The Answer for ``s``; None as soon as ``superseded()`` says a newer move came in
        (checked between stages and between the slices of the draws: a slice that started runs to
        its end). The draws run in consecutive slices (slices(): the first PROVISIONAL, then at
        most STORE_ALL each), the same numbers as one batch; where there is more than one,
        ``provisional(answer)`` is called with the Answer of the first slice alone
        (``provisional`` True in it) before the others run."""
        p = make_params(*s.gains, eps=s.eps)
        t0 = time.perf_counter()
        new_rate = s.gains not in self._floquet
        rate = self.floquet(s)
        x0 = sample_ics(s.count, s.radius, s.seed, s.measure)
        sizes = slices(s.count)
        sols, start, seconds = [], 0, {}
        for k, n in enumerate(sizes):
            sols.append(self._simulate(x0[start : start + n], p, s, store=k == 0 or s.count <= STORE_ALL))
            start += n
            if superseded():
                return None
            if k == 0 and len(sizes) > 1 and provisional is not None:
                first = self._answer(s, x0[:n], sols[:1], [n], rate, new_rate, t0, wait=False)
                provisional(dataclasses.replace(first, provisional=True))
                seconds["provisional"] = time.perf_counter() - t0
                if superseded():
                    return None
        ans = self._answer(s, x0, sols, sizes, rate, new_rate, t0, wait=True)
        if ans is not None:
            ans.seconds.update(seconds)
        return ans

    def _simulate(self, x0, p, s: Settings, store: bool) -> Solution:
        # states kept every `every` steps: one stride for every setting, since it is static in the
        # engine (one from the hitting time would compile on every move). Up to STORE_ALL draws
        # (and in the first slice) the batch keeps every trajectory's states, and the slowest is
        # read off it: the storing kernel costs less than the plain one and a rerun, which pays
        # the per-step cost of the whole horizon again for one lane. Storing changes no result.
        every = self.storing.every
        opts = Options(records=False, store_every=every if store else 0)
        return simulate(x0, p, tf=s.tf, dt=s.dt, options=opts)

    def _answer(self, s, x0, sols, sizes, rate, new_rate, t0, wait: bool) -> Answer:
        """The Answer of the draws ``x0`` that ran as ``sols`` (slices of ``sizes``): the
        statistics, the slowest trajectory, and the Floquet rate (waited for with ``wait``, else
        None where it is not ready yet)."""
        st = from_solutions(x0, sols, eps=s.eps, r=s.radius, measure=s.measure)
        t1 = time.perf_counter()
        slowest, converged = None, True
        worst = slowest_lane(sols)
        if worst is not None:
            k = int(np.searchsorted(np.cumsum(sizes), worst, side="right"))
            local = worst - int(sum(sizes[:k]))
            # read off the slice where it kept the states, else rerun alone with the slice's step
            # and parameter path (Solution.with_trajectory does either): the batch's trajectory
            slowest = sols[k].with_trajectory(local, points=self.storing.points(s))
            converged = bool(np.asarray(sols[k].converged).reshape(-1)[local])
        t2 = time.perf_counter()
        f, f_s = None, 0.0
        if wait or rate.done():
            f, f_s = rate.result()  # a failure is raised here, as if computed in line
        t3 = time.perf_counter()
        seconds = {
            "settle": t1 - t0,
            "slowest": t2 - t1,
            "floquet": f_s if new_rate else 0.0,
            "floquet_wait": t3 - t2,
        }
        return Answer(s, st, slowest, f, seconds, slowest_converged=converged)


PROVISIONAL = 64  # the draws of a move's first, provisional answer (the count slider's smallest)


def slices(count: int) -> list:
    """The sizes of the consecutive slices a move's draws run in: the first PROVISIONAL, then the
    largest power of two up to STORE_ALL that is left, each a size the explorer's warm-up builds
    (so no slice compiles), and a newer move waits for one slice at most."""
    out = [min(PROVISIONAL, count)]
    left = count - out[0]
    while left:
        n = 1 << (min(left, STORE_ALL).bit_length() - 1)
        out.append(n)
        left -= n
    return out


def slowest_lane(sols: list) -> int | None:
    """The slowest trajectory of a batch that ran as ``sols`` (consecutive slices), by its index
    in the whole: where some had not entered the ball by tf (and did not fail), the one of those
    farthest from the origin at tf; else the converged one with the largest hitting time; None
    where there is neither."""
    flat = lambda name: np.concatenate([np.asarray(getattr(x, name)).reshape(-1) for x in sols])
    conv, failed = flat("converged"), flat("failed")
    not_conv = ~conv & ~failed
    if not_conv.any():
        final = np.concatenate([np.asarray(x.final_state).reshape(-1, 5) for x in sols])
        return int(np.argmax(np.where(not_conv, np.linalg.norm(final, axis=-1), -np.inf)))
    if conv.any():
        return int(np.argmax(np.where(conv, flat("hitting_time"), -np.inf)))
    return None


def _timed(fn, *args, **kwargs):
    """(fn's value, the seconds it took): the time a stage took on its own thread."""
    t0 = time.perf_counter()
    return fn(*args, **kwargs), time.perf_counter() - t0
