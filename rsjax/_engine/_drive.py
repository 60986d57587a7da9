"""The one driver: host lanes in a kernel layout, dealt to the devices in fixed-capacity calls padded
with lanes that never step, written back after each call; and the loop that advances a stepper
until no lane is running. Every stepper (rsjax._engine._schedule's fixed step, _adaptive's pair)
is a Stepper: it says which lanes are still running and advances them by one round of calls."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, NamedTuple, Protocol

import jax
import numpy as np

from ._compile import Kernel, kernel, size_of
from ._config import EngineConfig
from ._layout import Layout
from ._result import EngineResult


class Dealt(NamedTuple):
    """Lanes placed for one kernel call: ``pos[i]`` is where lane ``idx[i]`` sits in the call."""

    idx: np.ndarray
    pos: np.ndarray


def deal(idx: np.ndarray, size: int, n_dev: int) -> Dealt:
    """Round-robin over the devices, so that each device gets an equal share, placed first."""
    i = np.arange(len(idx))
    return Dealt(idx, (i % n_dev) * size + i // n_dev)


class HostLanes:
    """A run's lanes on the host, in its kernels' layout: the rows F (floats) and N (integers) of
    (lane, const) and the shared scalars SF, SI; ``lane`` and ``c`` are views of the rows (written
    in place by the stepper's host side). ``pad``: one lane and its constants that never step."""

    def __init__(self, layouts: tuple[Layout, Layout], lane: Any, const: Any, pad: tuple[Any, Any], dtype):
        self.layout, out = layouts
        self.dtype = np.dtype(dtype)
        self.F, self.N, self.SF, self.SI = self.layout.pack((lane, const), self.dtype)
        self.n_lane_f, self.n_lane_i = out.n_f, out.n_i
        self.lane, self.c = self.layout.unpack(self.F, self.N, self.SF, self.SI, cast=False)
        self.pad_F, self.pad_N, _, _ = self.layout.pack(pad, self.dtype)
        self.n = int(lane.status.shape[0])

    def calls(self, kind: str, cfg: EngineConfig, idx: np.ndarray, n_dev: int) -> Iterator[tuple]:
        """(kernel, dealt, F, N) for each turn of ``kind`` over the lanes ``idx``, in the smallest
        of its sizes that holds them."""
        if not len(idx):
            return
        size = size_of(kind, cfg, -(-len(idx) // n_dev))
        fn: Kernel = kernel(kind, cfg, n_dev, size)
        total = size * n_dev
        for lo in range(0, len(idx), total):
            dealt = deal(idx[lo : lo + total], size, n_dev)
            F = np.repeat(self.pad_F, total, axis=1)
            N = np.repeat(self.pad_N, total, axis=1)
            F[:, dealt.pos] = self.F[:, dealt.idx]
            N[:, dealt.pos] = self.N[:, dealt.idx]
            yield fn, dealt, F, N

    def put(self, Fo: np.ndarray, No: np.ndarray, dealt: Dealt, where=None) -> None:
        """Write a call's lanes back to the lanes they came from (only where ``where`` holds)."""
        idx, pos = (dealt.idx, dealt.pos) if where is None else (dealt.idx[where], dealt.pos[where])
        self.F[: self.n_lane_f, idx] = Fo[:, pos]
        self.N[: self.n_lane_i, idx] = No[:, pos]


def pad_of(lane: Any, const: Any, **lane_values) -> tuple[Any, Any]:
    """One lane that never steps (``lane_values``: its status and what else marks it so) and
    harmless constants (ones), from a run's host lanes."""
    pad_lane = jax.tree_util.tree_map(lambda v: np.zeros_like(v[:1]), lane)
    pad_lane = pad_lane._replace(**{k: np.full(1, v, getattr(lane, k).dtype) for k, v in lane_values.items()})
    pad_c = jax.tree_util.tree_map(lambda v: np.ones_like(v[:1]) if np.ndim(v) else v, const)
    return pad_lane, pad_c


class Stepper(Protocol):
    """A way of stepping lanes: ``running()`` the lanes that still need a call, ``advance(idx)`` one
    round of kernel calls over them, ``result()`` the run's EngineResult in input order."""

    def running(self) -> np.ndarray: ...

    def advance(self, idx: np.ndarray) -> None: ...

    def result(self) -> EngineResult: ...


def drive(stepper: Stepper) -> EngineResult:
    """Advance a stepper until none of its lanes is running."""
    while True:
        idx = stepper.running()
        if not idx.size:
            return stepper.result()
        stepper.advance(idx)
