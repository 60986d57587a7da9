"""What the sweep fault tests compare and damage: every variable's values (NaNs included), the
chunks a run names as healed, and a chunk file flipped, truncated or swapped."""

from __future__ import annotations

import os

import numpy as np

CFG = """
[grid]
k_u = [3.0, 9.0]
k_v = 4.0
M = 1.5
T = [4.0, 6.0]
[initial_conditions]
kind = "sphere"
radius = 1.0
count = 6
seed = 0
[run]
tf = 150.0
dt = 0.05
floquet = false
chunk_size = 8
[output]
path = "out/sweep.nc"
"""
N_CHUNKS = 3


def assert_same(a, b):
    assert sorted(a.variables) == sorted(b.variables)
    for name in a.variables:
        x, y = a[name].values, b[name].values
        assert x.dtype == y.dtype and x.shape == y.shape, name
        if x.dtype.kind in "fiub":
            assert np.array_equal(x, y, equal_nan=True), name
        else:
            assert (x == y).all(), name


def healed_chunks(lines):
    """The chunks named by "recomputing it" lines, each line checked to be one line."""
    out = []
    for line in lines:
        assert "\n" not in line
        if line.endswith("recomputing it"):
            out.append(int(line.split("chunk ", 1)[1].split()[0]))
    return sorted(out)


def chunk_file(store, name, i):
    return (
        os.path.join(store, name, "c", str(i))
        if name != "done"
        else os.path.join(store, "done", "c", str(i), "0")
    )


def flip(path):
    b = bytearray(open(path, "rb").read())
    b[len(b) // 2] ^= 0x10
    open(path, "wb").write(bytes(b))


def truncate(path):
    b = open(path, "rb").read()
    open(path, "wb").write(b[: len(b) // 2])


def swap(a, b):
    x, y = open(a, "rb").read(), open(b, "rb").read()
    open(a, "wb").write(y)
    open(b, "wb").write(x)
