# pyright: basic
"""float64 inside rsjax's own calls: ``scoped`` wraps a public entry point so that it runs under
JAX's x64 context (``jax.enable_x64(True)``, thread-local), whatever the caller's JAX is set to,
and hands back what it computed as it is (numpy arrays and Python numbers, which carry their own
precision). The user's own JAX code keeps the user's setting.

Not every entry point is a candidate: the single-trajectory kernels (vector_field, regulator,
step ...), the Remark 2 coordinates and the metrics rsjax.metric builds are pure JAX functions a
user composes inside their own jit, grad or vmap, so they run at the precision of the caller's
trace, as any JAX library's functions do.

The engine compiles on a thread pool of its own, and JAX's x64 context is thread-local: until the
engine enters x64 itself on those threads, importing rsjax also keeps the process-wide switch on
(rsjax/__init__.py), and ``scoped`` only makes each call independent of a caller who turned it
off in a context of their own.
"""

from __future__ import annotations

import functools

import jax


def scoped(fn):
    """``fn`` run under ``jax.enable_x64(True)`` on the calling thread; its name, docstring and
    signature are fn's (functools.wraps), and ``__wrapped__`` is fn."""

    @functools.wraps(fn)
    def call(*args, **kwargs):
        with jax.enable_x64(True):
            return fn(*args, **kwargs)

    return call


def scoped_methods(cls, names):
    """Wrap the methods ``names`` of class ``cls`` with scoped, in place; returns cls."""
    for name in names:
        setattr(cls, name, scoped(getattr(cls, name)))
    return cls
