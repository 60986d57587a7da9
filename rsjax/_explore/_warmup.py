"""Every engine kernel the explorer's ranges can need, built once after the first answer, so that no
move compiles (tests/test_explore.py walks the tour of rsjax._explore._tour and counts).

A move can need, for each of the explorer's two engine configurations (the batch that keeps its
trajectories' states, up to STORE_ALL draws, and the one that does not, above), the fast kernel at
each size its counts reach as lanes finish, the careful and stiff kernels (stiff lanes: the high
gains) and both locate kernels. Which ones a setting needs is only known once it runs, so all are
built: about ten programs, compiled on the engine's own threads while the page already answers.

The configurations are written here as rsjax.simulate makes them for the explorer's settle call
(rsjax._simulate.plan_simulation): Options(records=False), a dt run, the paper's reference, the
parameters shared by the whole batch. A mismatch shows as compiles in that test."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math

from .._options import Options
from .._reference import PAPER
from ._settings import COUNTS

KINDS = ("careful", "stiff", "locate", "locate_w")


def engine_configs(store_every: int, n_store: int) -> tuple:
    """(the storing configuration, the plain one) of the explorer's settle calls."""
    from .. import _engine

    plain = _engine.EngineConfig.of(Options(records=False), PAPER)
    return dataclasses.replace(plain, store_every=store_every, n_store=n_store), plain


def needed(store_every: int, n_store: int, n_dev: int, store_all: int, counts=COUNTS) -> list:
    """(kind, cfg, size) of every kernel a move can need: the storing configuration's (the batches
    of up to ``store_all`` draws, and the slowest trajectory of a larger batch, rerun alone), and
    the plain one's for the counts above ``store_all``."""
    from .. import _engine

    storing, plain = engine_configs(store_every, n_store)
    out = []
    small = [1, *(c for c in counts if c <= store_all)]
    for cfg, cs in ((storing, small), (plain, [c for c in counts if c > store_all])):
        if not cs:
            continue
        # the fast kernel's size follows the lanes still running per device: every size from the
        # largest count's down to one lane's (the powers of two reach each of the engine's sizes)
        top = math.ceil(max(cs) / n_dev)
        sizes = sorted({_engine.size_of("fast", cfg, 2**j) for j in range(top.bit_length() + 1)})
        out += [("fast", cfg, s) for s in sizes]
        out += [(kind, cfg, _engine.size_of(kind, cfg)) for kind in KINDS]
    # the certificate's second opinion (the embedded pair), for lanes that come near the ball
    pair = _engine.pair_config(plain)
    out.append(("adaptive", pair, _engine.size_of("adaptive", pair)))
    return out


def build_all(kernels: list, n_dev: int) -> int:
    """Build the kernels (two at a time: XLA's compiler releases the GIL); those already built are
    only looked up. Returns how many were asked for."""
    from .. import _engine

    with concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="rsjax-warm") as pool:
        list(pool.map(lambda k: _engine.kernel(k[0], k[1], n_dev, k[2]), kernels))
    for ref in {cfg.reference for kind, cfg, _size in kernels if kind == "adaptive"}:
        _engine.start_shape(ref)  # the pair's start: its few small programs, built here too
    return len(kernels)
