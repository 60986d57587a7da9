"""Remark 2's change of coordinates (as corrected in rsjax._coordinates): a diffeomorphism between the
nilpotent coordinates zh1..zh5 and the state of (1) that carries the nilpotent system onto (1) with
(v, u) = (w1, w2)."""

import jax
import jax.numpy as jnp
import numpy as np
from helpers import SETTINGS, scalar, state5
from hypothesis import given

import rsjax


def _scale(p):
    a = np.abs(np.asarray(p, dtype=float))
    return 1.0 + a.max() ** 3  # the maps are cubic in their arguments


@SETTINGS
@given(state5)
def test_from_to_round_trip(p):
    s = rsjax.State(*p)
    back = rsjax.from_nilpotent(rsjax.to_nilpotent(s))
    assert isinstance(back, rsjax.State)
    np.testing.assert_allclose(np.array(back, dtype=float), np.array(p), rtol=0, atol=1e-13 * _scale(p))


@SETTINGS
@given(state5)
def test_to_from_round_trip(p):
    back = rsjax.to_nilpotent(rsjax.from_nilpotent(p))
    np.testing.assert_allclose(np.array(back, dtype=float), np.array(p), rtol=0, atol=1e-13 * _scale(p))


def test_from_nilpotent_concrete():
    # (x, y, z1, z2, z3) = (zh2, zh1, zh3, 2(zh5 + zh2 zh3), zh4 + zh3 zh1 + zh2^3/6), by hand
    zh = (1.0, 2.0, 3.0, 4.0, 5.0)
    assert tuple(float(a) for a in rsjax.from_nilpotent(zh)) == (2.0, 1.0, 3.0, 22.0, 4.0 + 3.0 + 8.0 / 6.0)


def _from_vec(zh):
    return jnp.stack(list(rsjax.from_nilpotent(tuple(zh[i] for i in range(5)))))


def _to_vec(s):
    return jnp.stack(list(rsjax.to_nilpotent(rsjax.State(*(s[i] for i in range(5))))))


_jac_from = jax.jit(jax.jacfwd(_from_vec))
_jac_to = jax.jit(jax.jacfwd(_to_vec))


@SETTINGS
@given(state5)
def test_jacobian_of_from_nilpotent_is_invertible(p):
    zh = jnp.asarray(p, dtype=jnp.float64)
    J = np.asarray(_jac_from(zh))
    # rows (y, x, z1, z3, z2) against columns (zh1, ..., zh5) are lower triangular with diagonal
    # (1, 1, 1, 1, 2), and that row order is an even permutation: det = 2 everywhere.
    assert abs(np.linalg.det(J) - 2.0) <= 1e-10 * _scale(p)
    # its inverse is the Jacobian of to_nilpotent at the image point (chain rule on the round trip)
    K = np.asarray(_jac_to(_from_vec(zh)))
    np.testing.assert_allclose(K @ J, np.eye(5), rtol=0, atol=1e-11 * _scale(p))
    np.testing.assert_allclose(J @ K, np.eye(5), rtol=0, atol=1e-11 * _scale(p))


@jax.jit
def _pushforward(zh, w1, w2):
    zh = tuple(zh[i] for i in range(5))
    field = rsjax.nilpotent_vector_field(zh, w1, w2)
    image, pushed = jax.jvp(rsjax.from_nilpotent, (zh,), (tuple(field),))
    target = rsjax.vector_field(image, w2, w1)  # (v, u) = (w1, w2): u = w2, v = w1
    return jnp.stack(list(image)), jnp.stack(list(pushed)), jnp.stack(list(target))


@SETTINGS
@given(state5, scalar, scalar)
def test_nilpotent_field_pushes_forward_to_system_1(p, w1, w2):
    image, pushed, target = (np.asarray(a) for a in _pushforward(jnp.asarray(p, dtype=jnp.float64), w1, w2))
    tol = 1e-12 * _scale(p) * (1.0 + abs(w1) + abs(w2))
    np.testing.assert_allclose(pushed, target, rtol=0, atol=tol)
    # and (1) itself, written out by hand at the image point
    x, y = image[0], image[1]
    np.testing.assert_allclose(pushed, [w2, w1, x * w1, x * x * w1, x * y * w1], rtol=0, atol=tol)
