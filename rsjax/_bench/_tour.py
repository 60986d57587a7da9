"""The explorer's tour rows (explore-tour-256, explore-tour-1024): every move of the fixed tour of
its slider ranges (rsjax._explore._tour), the corners included, timed from the slider set to the
answer drawn, with the XLA compilations counted from the first answer on."""

from __future__ import annotations

import time

import numpy as np

from ._own import _answered


def _explore_tour(case, count: int):
    import jax

    import rsjax
    from rsjax._explore._tour import TOUR, walk

    n_dev = rsjax.use_all_cores()
    compiled: list = []

    def seen(event, duration_secs, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            compiled.append(event)

    t0 = time.perf_counter()
    # in the calling thread; returns once the first answer is drawn and every kernel is built
    # landscape=None: no heatmap (explore's docstring; its signature leaves the parameter unannotated)
    ex = rsjax.explore(count=count, landscape=None, background=False, tf=case["tf"], dt=case["dt"])  # pyright: ignore[reportArgumentType]
    first = time.perf_counter() - t0
    jax.monitoring.register_event_duration_secs_listener(seen)
    stages = []
    times = []
    for move in TOUR:
        times += walk(ex, (move,))
        stages.append(ex.seconds)
    jax.monitoring.unregister_event_duration_listener(seen)
    slowest = int(np.argmax(times))
    med = lambda k: float(np.median([s[k] for s in stages]))
    return dict(
        seconds=float(np.median(times)),
        compile_s=first,
        hits=_answered(ex).settle.hitting_times,
        trajectories=count,
        own_ics=True,
        devices=n_dev,
        move_s_median=float(np.median(times)),
        move_s_max=float(times[slowest]),
        moves=len(times),
        slowest_move={"move": TOUR[slowest], "stages_s": stages[slowest]},
        compiles_after_first_answer=len(compiled),
        stage_s_median={k: med(k) for k in ("settle", "slowest", "floquet", "drawing")},
    )
