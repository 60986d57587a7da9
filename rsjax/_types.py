"""Type aliases the annotations share (this module imports nothing of rsjax)."""

from __future__ import annotations

from typing import Any, TypeAlias

# A quantity where the math runs: a Python float, a NumPy array (a batch of settings or states), or
# a JAX array (traced under jit, vmap and grad). The alias is Any: it names what a field holds and
# leaves the arithmetic to the array libraries' own types, where ``object`` said nothing and made
# every operator on a field a type error.
Real: TypeAlias = Any
