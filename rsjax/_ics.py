"""Initial conditions: seeded samples on the sphere or in the ball, and arrays read from files."""

from __future__ import annotations

import numpy as np

from . import _checks


def load_ics(path: str, name: str = "--ics") -> np.ndarray:
    """Initial conditions from a .npy or .csv file of shape (N, 5); errors name ``name``."""
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy's "no data" warning: the error below says it
            if path.endswith(".npy"):
                arr = np.load(path, allow_pickle=False)
            else:
                arr = np.loadtxt(path, delimiter=",", ndmin=2)
    except (OSError, ValueError) as e:
        raise ValueError(f"{name}: cannot read {path!r}: {str(e).splitlines()[0]}") from None
    return _checks.initial_state(arr, "list", name=f"{name} ({path!r})")


KINDS = ("sphere", "ball", "mixed")
# The one default measure of every sampled batch (settle, settle_surface, landscape and its sweep
# TOML, the explorer, the CLI): the sphere |x| = r. T(eps, r) is a supremum over the ball and the
# hitting time grows with |x^(0)|, so the sphere's draws hold the slow cases; a default that
# differed between entries gave two medians for one point (245.9 s mixed, 257.9 s sphere).
MEASURE = "sphere"
# each sample is 5 float64 (40 bytes) held at once, and every one is simulated: 10^8 is 4 GB
MAX_SAMPLES = 10**8


def sample_ics(count: int, r: float, seed: int, kind: str = MEASURE) -> np.ndarray:
    """Initial conditions in R^5: "sphere" (uniform on |x| = r), "ball" (uniform in |x| <= r), or
    "mixed" (half of each; the sphere half first)."""
    count = _checks.integer("count", count, maximum=MAX_SAMPLES)
    r = _checks.positive_scalar("r", r)
    seed = _checks.integer("seed", seed, minimum=0)
    return _draw(count, r, seed, _checks.choice("kind", kind, KINDS))


def _draw(count: int, r: float, seed: int, kind: str) -> np.ndarray:
    if kind == "mixed":
        n_s = (count + 1) // 2
        return np.concatenate([_draw(n_s, r, seed, "sphere"), _draw(count - n_s, r, seed + 1, "ball")])
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(count, 5))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    if kind == "sphere":
        return r * g
    return r * g * rng.uniform(size=(count, 1)) ** (1 / 5)
