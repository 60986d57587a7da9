"""A fixed tour of the explorer's slider ranges, the corners included: what `rsjax bench` times
(rows explore-tour-256 and explore-tour-1024) and what tests/test_explore.py walks to count
compiles. Each entry is one move (Explorer.set), from the paper's point (18) and back to it."""

from __future__ import annotations

import time

from .._params import PAPER_VALUES
from ._settings import COUNTS, SLIDERS

_LO = {k: sl.lo for k, sl in SLIDERS.items()}
_HI = {k: sl.hi for k, sl in SLIDERS.items()}
P = PAPER_POINT = dict({k: PAPER_VALUES[k] for k in ("k_u", "k_v", "M", "T", "eps")}, radius=1.0)

# the four corners of the gains, then each other slider to both ends and back, then the corners of
# the whole box (the stiffest: high gains with a large, fast reference; the slackest: low gains
# with a small, slow one), a step inside the high-gain corner, and home
TOUR = (
    dict(k_u=_HI["k_u"], k_v=_HI["k_v"]),
    dict(k_u=_LO["k_u"]),
    dict(k_v=_LO["k_v"]),
    dict(k_u=_HI["k_u"]),
    dict(k_u=P["k_u"], k_v=P["k_v"]),
    dict(M=_LO["M"]),
    dict(M=_HI["M"]),
    dict(M=P["M"]),
    dict(T=_LO["T"]),
    dict(T=_HI["T"]),
    dict(T=2.3),  # a T whose batch has one step more (60001 at the default tf and dt)
    dict(T=P["T"]),
    dict(eps=_LO["eps"]),
    dict(eps=_HI["eps"]),
    dict(eps=P["eps"]),
    dict(radius=_LO["radius"]),
    dict(radius=_HI["radius"]),
    dict(radius=P["radius"]),
    dict(k_u=_HI["k_u"], k_v=_HI["k_v"], M=_HI["M"], T=_LO["T"]),
    dict(eps=_LO["eps"], radius=_HI["radius"]),
    dict(k_u=_LO["k_u"], k_v=_LO["k_v"], M=_LO["M"], T=_HI["T"], eps=_HI["eps"], radius=_LO["radius"]),
    dict(P, k_u=7.94, k_v=7.94),
    PAPER_POINT,
)
# the count slider end to end and back to the explorer's default (timed apart: a move's cost grows
# with its count)
COUNT_MOVES = tuple(dict(count=c) for c in (*COUNTS, 256))


def walk(ex, moves=TOUR) -> list[float]:
    """Make each move on the Explorer ``ex`` (one that answers in the calling thread: background
    False) and return each move's seconds, from the slider set to the answer drawn."""
    times = []
    for move in moves:
        t0 = time.perf_counter()
        ex.set(**move)
        times.append(time.perf_counter() - t0)
        if ex.error is not None:
            raise RuntimeError(f"explore tour: {move}: {ex.error}")
    return times
