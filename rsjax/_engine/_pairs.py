"""Embedded Runge-Kutta pairs as data: the tableau of the propagated solution, the weights of its
error estimate and the orders the step-size controller needs. The adaptive path
(rsjax._engine._adaptive) reads nothing else of a pair."""

from __future__ import annotations

from typing import NamedTuple


class Pair(NamedTuple):
    """An explicit embedded pair. ``a[q]`` holds the coefficients of stage q on the stages before
    it; ``b`` the weights of the propagated solution (of order ``order``); ``e`` the weights of the
    difference between it and the embedded one (of order ``est_order``), so that h * sum(e_q k_q)
    estimates the local error. ``fsal``: the last stage is evaluated at the new state, so it is the
    next step's first."""

    name: str
    c: tuple
    a: tuple
    b: tuple
    e: tuple
    order: int
    est_order: int  # the order the step-size controller treats the error estimate as
    fsal: bool
    e_order: int  # the order of the solution with the weights b - e
    # a second estimate for Hairer's combined error of DOP853 (|e|^2 / sqrt(|e|^2 + 0.01 |e3|^2),
    # of the order est_order), None for a plain pair
    e3: tuple | None = None


def _diff(b, bhat):
    return tuple(x - y for x, y in zip(b, bhat))


_DP5_B = (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84, 0.0)
_DP5_BHAT = (5179 / 57600, 0.0, 7571 / 16695, 393 / 640, -92097 / 339200, 187 / 2100, 1 / 40)

DOPRI5 = Pair(
    name="dopri5",
    c=(0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0),
    a=(
        (),
        (1 / 5,),
        (3 / 40, 9 / 40),
        (44 / 45, -56 / 15, 32 / 9),
        (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
        (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
        _DP5_B[:6],
    ),
    b=_DP5_B,
    e=_diff(_DP5_B, _DP5_BHAT),
    order=5,
    est_order=4,
    fsal=True,
    e_order=4,
)
"""Dormand and Prince's 5(4) pair (Hairer, Norsett and Wanner, Table II.5.2), propagating the
fifth-order solution (local extrapolation); its last stage is the next step's first."""


def _numbers(text: str) -> tuple:
    return tuple(float(x) for x in text.split())


def _rows(text: str) -> tuple:
    """A tableau's rows below the diagonal from text (rows ended by ";"), the first row empty."""
    return ((),) + tuple(_numbers(row) for row in text.split(";")[:-1])


# Dormand and Prince's 8(5,3) coefficients as in SciPy's dop853_coefficients (which transcribes
# Hairer's Fortran): the rows of A below the diagonal, each row ended by ";", then c, b and the two
# error weights (b - bhat5 and b - bhat3)
_DOP853_A = _rows("""
    0.05260015195876773 ;
    0.0197250569845379 0.0591751709536137 ;
    0.02958758547680685 0.0 0.08876275643042054 ;
    0.2413651341592667 0.0 -0.8845494793282861 0.924834003261792 ;
    0.037037037037037035 0.0 0.0 0.17082860872947386 0.12546768756682242 ;
    0.037109375 0.0 0.0 0.17025221101954405 0.06021653898045596 -0.017578125 ;
    0.03709200011850479 0.0 0.0 0.17038392571223998 0.10726203044637328 -0.015319437748624402
    0.008273789163814023 ;
    0.6241109587160757 0.0 0.0 -3.3608926294469414 -0.868219346841726 27.59209969944671
    20.154067550477894 -43.48988418106996 ;
    0.47766253643826434 0.0 0.0 -2.4881146199716677 -0.590290826836843 21.230051448181193
    15.279233632882423 -33.28821096898486 -0.020331201708508627 ;
    -0.9371424300859873 0.0 0.0 5.186372428844064 1.0914373489967295 -8.149787010746927
    -18.52006565999696 22.739487099350505 2.4936055526796523 -3.0467644718982196 ;
    2.273310147516538 0.0 0.0 -10.53449546673725 -2.0008720582248625 -17.9589318631188
    27.94888452941996 -2.8589982771350235 -8.87285693353063 12.360567175794303 0.6433927460157636 ;
    0.054293734116568765 0.0 0.0 0.0 0.0 4.450312892752409 1.8915178993145003 -5.801203960010585
    0.3111643669578199 -0.1521609496625161 0.20136540080403034 0.04471061572777259 ;
""")
_DOP853_C = _numbers("""
    0.0 0.05260015195876773 0.0789002279381516 0.1183503419072274 0.2816496580927726
    0.3333333333333333 0.25 0.3076923076923077 0.6512820512820513 0.6 0.8571428571428571 1.0 1.0
""")
_DOP853_B = _numbers("""
    0.054293734116568765 0.0 0.0 0.0 0.0 4.450312892752409 1.8915178993145003 -5.801203960010585
    0.3111643669578199 -0.1521609496625161 0.20136540080403034 0.04471061572777259 0.0
""")
_DOP853_E5 = _numbers("""
    0.01312004499419488 0.0 0.0 0.0 0.0 -1.2251564463762044 -0.4957589496572502 1.6643771824549864
    -0.35032884874997366 0.3341791187130175 0.08192320648511571 -0.022355307863886294 0.0
""")
_DOP853_E3 = _numbers("""
    -0.18980075407240762 0.0 0.0 0.0 0.0 4.450312892752409 1.8915178993145003 -5.801203960010585
    -0.4226823213237919 -0.1521609496625161 0.20136540080403034 0.02265179219836082 0.0
""")

DOP853 = Pair(
    name="dop853",
    c=_DOP853_C,
    a=_DOP853_A,
    b=_DOP853_B,
    e=_DOP853_E5,
    order=8,
    est_order=7,
    fsal=True,
    e_order=5,
    e3=_DOP853_E3,
)
"""Dormand and Prince's 8(5,3) pair (Hairer, Norsett and Wanner, II.10; coefficients as in
SciPy's dop853_coefficients, which transcribes Hairer's Fortran): twelve stages and the first of
the next step; its error is Hairer's combination of a fifth- and a third-order estimate, which
behaves as of order 7."""

PAIRS = {"dopri5": DOPRI5, "dop853": DOP853}
