"""rsjax._checks: the one place every input is checked, each error naming its parameter."""

from __future__ import annotations

import dataclasses
import datetime
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import rsjax
from rsjax import _checks


@pytest.mark.parametrize(
    "bad, what",
    [
        (True, "a number"),
        ("3", "a number"),
        (1 + 2j, "complex"),
        (np.array([1.0, 2.0 + 1j]), "complex"),
        (np.datetime64("2026-01-01"), "datetimes"),
        (np.ma.masked_array([1.0, 2.0], mask=[False, True]), "masked"),
        ([1.0, [2.0, 3.0]], "an array of numbers"),
        (np.array([True, False]), "booleans"),
        (None, "None"),
    ],
)
def test_real_refuses_what_is_not_a_real_number(bad, what):
    with pytest.raises(ValueError, match=f"^k_u: .*{what}"):
        _checks.real("k_u", bad)


@given(st.lists(st.floats(min_value=1e-300, max_value=1e300), min_size=1, max_size=8))
def test_positive_accepts_positive_finite_floats_unchanged(values):
    np.testing.assert_array_equal(_checks.positive("M", values), np.asarray(values, np.float64))


@pytest.mark.parametrize("bad", [0.0, -1.0, np.inf, np.nan, []])
def test_positive_refuses(bad):
    with pytest.raises(ValueError, match="^T: "):
        _checks.positive("T", bad)


@pytest.mark.parametrize("bad, minimum", [(True, 1), (2.0, 1), (0, 1), (-1, 0), ("4", 1), (np.float64(3), 1)])
def test_integer_refuses_non_integers_and_small_ones(bad, minimum):
    with pytest.raises(ValueError, match="^count: "):
        _checks.integer("count", bad, minimum=minimum)


def test_integer_accepts_numpy_integers_and_bounds_from_above():
    assert _checks.integer("count", np.int64(7)) == 7
    with pytest.raises(ValueError, match="at most 10"):
        _checks.integer("count", 11, maximum=10)


@pytest.mark.parametrize(
    "x0, kind",
    [
        ((0, 0, 0, -1), "batch"),
        (np.zeros((2, 2, 5)), "list"),
        (np.zeros((2, 5)), "one"),
        (np.full(5, np.nan), "batch"),
        (np.zeros((0, 5)), "batch"),
    ],
)
def test_initial_state_shapes_and_values(x0, kind):
    with pytest.raises(ValueError, match="^initial_state: "):
        _checks.initial_state(x0, kind)


def test_initial_state_list_promotes_one_state():
    assert _checks.initial_state(rsjax.PAPER_X0, "list").shape == (1, 5)


def test_every_entry_point_uses_the_same_initial_state_check():
    """simulate, gradient, tune and the oracles refuse the same bad state with the same message."""
    from rsjax._oracles import scipy_hitting_time

    bad = (0.0, 0.0, np.nan, -1.0, 1.0)
    messages = set()
    for call in (
        lambda: rsjax.simulate(bad),
        lambda: rsjax.gradient("hitting_time", initial_state=bad),
        lambda: rsjax.tune(bad),
        lambda: scipy_hitting_time(bad, rsjax.params(), tf=1.0),
    ):
        with pytest.raises(ValueError) as e:
            call()
        messages.add(str(e.value).split(":", 1)[1])
    assert messages == {" contains NaN or infinite values"}


def test_params_broadcast_and_scalar():
    with pytest.raises(ValueError, match="^params: shapes do not broadcast"):
        _checks.params(rsjax.params(k_u=np.ones(2), k_v=np.ones(3)))
    with pytest.raises(ValueError, match="^k_u: must be a single number"):
        _checks.params(rsjax.params(k_u=np.ones(2)), scalar=True)
    with pytest.raises(ValueError, match="^params: expected rsjax.Params"):
        _checks.params({"k_u": 1.0})


def test_times_counts_steps_of_the_shortest_period():
    with pytest.raises(ValueError, match="^dt: "):
        _checks.times(10.0, 1.0, 6.0)
    with pytest.raises(ValueError, match="^tf: .*2\\^31"):
        _checks.times(1e8, 1e-2, 6.0)


def test_simulate_counts_the_steps_of_mixed_periods():
    """dt fits the horizon for T = 6, but T = 0.01 steps at T / n_p, far below dt (issue 16)."""
    with pytest.raises(ValueError, match="^tf: .*2\\^31"):
        rsjax.simulate(rsjax.PAPER_X0, rsjax.params(T=np.array([6.0, 0.1])), tf=4e7, dt=0.006)


def test_writable_refuses_a_directory_for_a_file(tmp_path):
    (tmp_path / "d.nc").mkdir()
    with pytest.raises(ValueError, match="is a directory"):
        _checks.writable(str(tmp_path / "d.nc"), "out")
    assert _checks.writable(str(tmp_path / "sub" / "x.nc"), "out").endswith("x.nc")
    with pytest.raises(ValueError, match="^out: must be a path"):
        _checks.writable(5, "out")
    (tmp_path / "f").write_text("")
    with pytest.raises(ValueError, match="is a file, not a directory"):
        _checks.writable(str(tmp_path / "f" / "x.nc"), "out")


def test_memory_is_planned_before_a_run():
    """Options that would ask for more than half the RAM are refused before anything compiles."""
    with pytest.raises(ValueError, match="^record_periods: .*GiB"):
        rsjax.simulate(rsjax.PAPER_X0, options=rsjax.Options(record_periods=10**9))
    with pytest.raises(ValueError, match="^store_every: .*GiB"):
        rsjax.simulate(np.tile(rsjax.PAPER_X0, (1000, 1)), tf=1e5, options=rsjax.Options(store_every=1))
    with pytest.raises(ValueError, match="^count: "):
        rsjax.sample_ics(10**10, 1.0, 0)


@pytest.mark.parametrize(
    "field, value",
    [
        ("steps_per_period", 2),
        ("steps_per_period", 17),
        ("records", 1),
        ("near_miss_margin", 0.03),
        ("stiff_limit", True),
        ("devices", 0),
        ("pad_to", 0),
        ("store_every", -1),
    ],
)
def test_options_refuse(field, value):
    with pytest.raises(ValueError, match=f"^{field}: "):
        rsjax.Options(**{field: value})


def test_options_may_be_a_dict_of_its_fields():
    a = rsjax.simulate(rsjax.PAPER_X0, tf=150.0, options={"dtype": "float32", "records": False})
    assert a.config["dtype"] == "float32" and not a.config["records"]
    with pytest.raises(ValueError, match="^options.dtyp: unknown option"):
        rsjax.simulate(rsjax.PAPER_X0, options={"dtyp": "float32"})
    with pytest.raises(ValueError, match="^options: expected rsjax.Options or a dict"):
        rsjax.simulate(rsjax.PAPER_X0, options=["float32"])  # pyright: ignore[reportArgumentType]  (a wrong type)


def test_devices_beyond_those_present_are_refused_before_the_run():
    with pytest.raises(ValueError, match="^devices: 64 asked"):
        rsjax.simulate(rsjax.PAPER_X0, options=rsjax.Options(devices=64))


def test_plan_simulation_checks_and_estimates_without_compiling():
    from rsjax import _engine

    before = _engine.compiles()
    plan = rsjax.plan_simulation(
        rsjax.sample_ics(100, 1.0, 0), rsjax.params(T=np.array([6.0, 3.0])[:, None]), tf=300.0, product=True
    )
    assert _engine.compiles() == before
    assert plan.trajectories == 200 and plan.batch_shape == (100, 2, 1)
    assert plan.steps_per_period == 600 and plan.steps_max == 60000  # the shortest T steps finest
    assert plan.to_dict()["batch_shape"] == [100, 2, 1]


@pytest.mark.parametrize(
    "raw, key",
    [
        ({"grid": {"k_u": True}}, "grid.k_u"),
        ({"grid": {"k_u": "abc"}}, "grid.k_u"),
        ({"grid": {"k_u": [1.0, [2.0]]}}, "grid.k_u"),
        ({"grid": {"k_u": [[1.0, 2.0]]}}, "grid.k_u"),
        ({"grid": {"M": {"start": 1, "stop": 2, "num": True}}}, "grid.M.num"),
        ({"grid": {"M": {"start": 1, "stop": 2, "num": 3, "log": "no"}}}, "grid.M.log"),
        ({"run": {"floquet": "no"}}, "run.floquet"),
        ({"initial_conditions": {"seed": -1}}, "initial_conditions.seed"),
        ({"initial_conditions": {"count": True}}, "initial_conditions.count"),
        ({"initial_conditions": {"count": 10**10}}, "initial_conditions.count"),
        (
            {"initial_conditions": {"kind": "file", "path": "x.npy", "radius": 2.0}},
            "initial_conditions.radius",
        ),
        ({"output": {"path": 5}}, "output.path"),
        ({"run": {"tf": datetime.date(2026, 1, 1)}}, "run.tf"),
        ({"run": {"dt": 0.01, "tol": 1e-3}}, "run.tol"),
    ],
)
def test_sweep_config_names_the_key(raw, key):
    with pytest.raises(ValueError, match=f"^{key}: "):
        rsjax.SweepConfig.from_dict(raw)


def test_sweep_config_is_a_read_only_mapping_of_its_sections():
    cfg = rsjax.SweepConfig.from_dict({"grid": {"k_u": [1.0, 2.0]}})
    assert cfg["grid"]["k_u"] == [1.0, 2.0] and set(cfg) == {"grid", "initial_conditions", "run", "output"}
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.run = {}  # pyright: ignore[reportAttributeAccessIssue]  (refused: read-only)
    assert cfg.replace(output={"path": "x.zarr"})["output"]["path"] == "x.zarr"
    assert rsjax.SweepConfig.from_dict(cfg.to_dict()).to_dict() == cfg.to_dict()
    with pytest.raises(ValueError, match="^config: expected a mapping"):
        rsjax.run_sweep([1, 2])  # pyright: ignore[reportArgumentType]  (a wrong type)


# ---- refusals before any work (issue 24, 30) ---------------------------------------------------

GiB = 2**30


SIMULATE_REFUSALS = [  # (kwargs, the name first in the message): each refused at once, no allocation
    ({"tf": 1e6, "dt": 0.01, "options": rsjax.Options(store_every=1)}, "store_every"),
    ({"x0": np.broadcast_to(np.asarray(rsjax.PAPER_X0, float), (10**9, 5))}, "initial_state"),
]


@pytest.mark.parametrize("kw, name", SIMULATE_REFUSALS, ids=[n for _k, n in SIMULATE_REFUSALS])
def test_simulate_counts_every_padded_lane_and_refuses_at_once(ram, kw, name):
    # before: store_every ran on past 90 s (stored states allocated for every padded lane, the
    # estimate counting trajectories), pad_to and a broadcast batch ended in MemoryError
    ram(16 * GiB)
    kw = dict(kw)
    x0 = kw.pop("x0", rsjax.PAPER_X0)
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=rf"^{name}: .* GiB, more than half of this machine's 16 GiB") as e:
        rsjax.plan_simulation(x0, **kw)
    assert time.perf_counter() - t0 < 5 and "\n" not in str(e.value)


def test_stored_states_beyond_the_available_memory_are_refused_naming_store_every_and_tf(ram):
    # before: with half the RAM (12 GiB) above the estimate (11.2 GiB) but less of it free, the run
    # started and ended in a MemoryError for 763 MiB
    ram(24 * GiB, available=4 * GiB)
    t0 = time.perf_counter()
    with pytest.raises(ValueError) as e:
        rsjax.plan_simulation(rsjax.PAPER_X0, tf=1e6, options=rsjax.Options(store_every=1))
    msg = str(e.value)
    assert msg.startswith("store_every: 1 over tf=1e+06 s (100000000 stored states"), msg
    assert msg.endswith("more than the 4 GiB this machine has available now"), msg
    assert time.perf_counter() - t0 < 5 and "\n" not in msg
    ram(24 * GiB, available=20 * GiB)  # the same request where that much is free: planned
    assert rsjax.plan_simulation(rsjax.PAPER_X0, tf=1e6, options=rsjax.Options(store_every=1)).stored_states


def test_simulate_estimate_counts_the_stored_states_of_a_kernel_call(ram):
    ram(16 * GiB)
    one = rsjax.plan_simulation(rsjax.PAPER_X0, tf=2e4, dt=0.01, options=rsjax.Options(store_every=1))
    # the trajectory's stored states (three copies), and a kernel call's: every lane of it holds a
    # segment's states (rsjax._engine's fixed sizes)
    from rsjax import _engine

    call = _engine.size_of("fast", _engine.EngineConfig(store_every=1)) * one.devices
    slots = _engine.store_slots(_engine.EngineConfig(store_every=1))
    assert one.memory_bytes >= 8 * 5 * (3 * one.stored_states + call * slots)


def test_pad_to_is_refused_naming_it():
    """pad_to did nothing (every call has the kernel's fixed size): any value is refused."""
    for value in (10**9, 0, 4096):
        with pytest.raises(ValueError, match=r"^pad_to: removed"):
            rsjax.Options(pad_to=value)
    assert rsjax.Options(pad_to=None).pad_to is None


BAD_INPUTS = [  # (call, the message's start): one line naming what was typed, before any work
    (lambda: rsjax.plan_simulation(rsjax.PAPER_X0, rsjax.params(T=1e300)), r"T: the period T=1e\+300 s"),
    (lambda: rsjax.plan_simulation(rsjax.PAPER_X0, tol=1e-300), r"tol: must be at least 1e-15 s"),
    (lambda: rsjax.plan_simulation(rsjax.PAPER_X0, tol=1e-3, tf=1e10), r"tol: .*2\^31 steps"),
    (lambda: rsjax.metric("hitting_time", T=6.0, tf=60.0, dt=0.0), r"dt: must be positive"),
    (lambda: rsjax.metric("hitting_time", T=float("nan"), tf=60.0, dt=0.01), r"T: must be positive"),
    (
        lambda: rsjax.plan_simulation(rsjax.PAPER_X0, dt=1e-9, tf=1),
        r"dt: the period T=6 s at a step of dt=1e-09",
    ),
    (lambda: rsjax.plan_simulation(rsjax.PAPER_X0, dt=1e-300, tf=1), r"dt: "),
    (lambda: rsjax.floquet(rsjax.params(), rtol=float("nan")), r"rtol: must be a number in \(0, 1\)"),
    (lambda: rsjax.settle_surface([0.05], [-1.0]), r"r_values: must be positive"),
]


@pytest.mark.parametrize("k", range(len(BAD_INPUTS)))
def test_bad_inputs_are_named_in_one_line(k):
    # before: OverflowError from JAX, int32 OverflowError, ZeroDivisionError, "cannot convert float
    # NaN to integer", rtol=nan accepted, settle_surface's radii checked after the Floquet rates
    call, start = BAD_INPUTS[k]
    with pytest.raises(ValueError, match="^" + start) as e:
        call()
    assert "\n" not in str(e.value)
