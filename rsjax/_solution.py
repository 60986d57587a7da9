"""Solution: the per-trajectory results of simulate(), with the configuration that made them."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from ._margins import margins, near_miss
from ._options import Options
from ._reference import Reference
from ._solution_arrays import period_norms, stored
from ._status import FINAL, Status


def _none_if_nan(a):
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 0:
        return None if not np.isfinite(a) else float(a)
    return [_none_if_nan(b) for b in a]


@dataclasses.dataclass(frozen=True, eq=False)
class Solution:
    """Per-trajectory results; every array has the batch shape B in front.

    status: rsjax.Status values as int8 (CONVERGED, NOT_CONVERGED: the horizon was reached, FAILED:
        a non-finite or diverging state); ``status_names`` gives the strings, ``success`` and
        ``message`` what they mean.
    hitting_time: first instant with |x^| < eps, located inside the step; NaN unless converged.
    final_state (*B, 5): the state where the trajectory stops (at the hitting time if converged,
        at the horizon if not, the last good state if failed).
    max_norm, peak_u, peak_v, effort (integral of u^2 + v^2 dt), period_norms (*B, K): |x^(kT)|
        for k = 1..K (NaN past the horizon or after a failure).
    entry_margin: how far below eps the dip that entered went, 1 - min|x^| / eps over it (the
        tracking law continued past the entry to its lowest point); NaN unless converged.
    prior_margin: how close the closest earlier approach came, min over the local minima of |x^|
        before the entry of |x^| / eps - 1. Approaches are measured where they come within 2.5%
        of eps (closer ones are what make a hitting time fragile): +inf where none did.
    near_miss: the hitting time is ill-conditioned: entry_margin or prior_margin is below
        ``options.near_miss_margin``. There a change of eps, of the
        state or of the step by that relative amount can move the hitting time by about T/2. Or the
        certificate could not vouch for it: with dt, a lane whose margin is within reach of the
        step's error is flagged at a fine step, and at a coarse one checked against the embedded
        pair (config["refined"] counts the checked lanes) and flagged where a margin lies within
        its estimated error of the near-miss margin, or the two disagree on the status, the flags
        or the pass that entered (config["refined_unverified"] counts the lanes these rules flag);
        with tol, where the runs at two tolerances could not vouch for it.
    times, states: the stored coarse trajectory, when Options.store_every > 0.
    params: the parameters of each trajectory (broadcast to B).
    options, tf, dt, tol, steps_per_period: how it was run, typed (dt: the step, the largest one
        with tol; steps_per_period: None with tol); config: the same and the rest of the run's
        settings as a JSON-ready dict, the recorded view (to_dict, to_xarray's attributes).
    """

    status: np.ndarray
    hitting_time: np.ndarray
    final_state: np.ndarray
    max_norm: np.ndarray
    peak_u: np.ndarray
    peak_v: np.ndarray
    effort: np.ndarray
    period_norms: np.ndarray
    entry_margin: np.ndarray
    prior_margin: np.ndarray
    near_miss: np.ndarray
    horizon: np.ndarray
    initial_state: np.ndarray
    params: dict
    config: dict
    times: np.ndarray | None = None
    states: np.ndarray | None = None
    reference: Reference | None = None
    options: Options = dataclasses.field(default_factory=Options)
    tf: float | None = None
    dt: float | None = None
    tol: float | None = None
    steps_per_period: int | None = None
    # simulate with tf and the reference bound: (initial_state, params, options) -> Solution, for
    # with_trajectory (given by simulate, which this module does not import)
    rerun: Callable[..., Solution] | None = dataclasses.field(default=None, repr=False)

    @classmethod
    def from_engine(cls, res, flat_x, flat_p, shape, config, reference, **run):
        """The Solution of the engine's EngineResult ``res`` (flat lanes) in the batch's ``shape``;
        ``run``: the typed fields (options, tf, dt, tol, steps_per_period, rerun)."""
        # a failed lane may hold huge values: its norms may overflow to inf, which is what they are
        with np.errstate(over="ignore", invalid="ignore"):
            return cls._from_engine(res, flat_x, flat_p, shape, config, reference, run)

    @classmethod
    def _from_engine(cls, res, flat_x, flat_p, shape, config, reference, run):
        options = run["options"]
        code = res.status.astype(np.int64)
        code = np.where(code == Status.RUNNING, Status.NOT_CONVERGED, code)
        hitting = res.hitting_time
        final = res.state.T.copy()
        n2max = np.maximum(res.n2max, (final**2).sum(axis=1))
        entry_margin, prior_margin = margins(res, flat_p["eps"])
        flagged = near_miss(entry_margin, prior_margin, options.near_miss_margin) | res.unverified
        times = states = None
        if options.store_every:
            times, states = stored(res, flat_x, final, hitting, options.store_every)

        def r(a):
            return a.reshape(shape + a.shape[1:])

        return cls(
            status=r(code),
            hitting_time=r(hitting),
            final_state=r(final),
            max_norm=r(np.sqrt(n2max)),
            peak_u=r(res.peak_u),
            peak_v=r(res.peak_v),
            effort=r(res.effort),
            period_norms=r(period_norms(res, flat_p["T"], final, hitting)),
            entry_margin=r(entry_margin),
            prior_margin=r(prior_margin),
            near_miss=r(flagged),
            horizon=r(res.horizon),
            initial_state=r(flat_x.copy()),
            params={k: r(v) for k, v in flat_p.items()},
            config=config,
            times=None if times is None else r(times),
            states=None if states is None else r(states),
            reference=reference,
            **run,
        )

    # ---- views -------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple:
        return self.status.shape

    @property
    def status_names(self) -> np.ndarray:
        """Each trajectory's status as a string: "converged", "not_converged" or "failed"."""
        names = np.empty(self.status.shape, dtype=object)
        for code in FINAL:
            names[self.status == code] = code.label
        return names

    @property
    def converged(self) -> np.ndarray:
        """Whether each trajectory entered the eps-ball within its horizon."""
        return self.status == Status.CONVERGED

    @property
    def failed(self) -> np.ndarray:
        """Whether each trajectory failed (a non-finite or diverging state)."""
        return self.status == Status.FAILED

    @property
    def success(self) -> bool:
        """Every trajectory converged (scipy's OptimizeResult.success, for the whole batch)."""
        return bool(np.all(self.status == Status.CONVERGED))

    @property
    def message(self) -> str:
        """What happened, in one line: the counts by status and what each means."""
        parts = [
            f"{int((self.status == code).sum())} {code.label} ({code.message})"
            for code in FINAL
            if np.any(self.status == code)
        ]
        return f"{self.status.size} trajectories: " + "; ".join(parts)

    @property
    def peak_control(self) -> np.ndarray:
        """max(|u|, |v|) over the run."""
        return np.maximum(self.peak_u, self.peak_v)

    def summary(self):
        """Counts by status and hitting-time statistics, as a dict that prints as ``rsjax
        simulate``'s text (rsjax.Summary: ``print(sol.summary())``; one line per trajectory, each
        naming its point, for the first ten). ``hitting_time_max`` is the worst case,
        as in rsjax sweep: inf where some trajectory did not converge (not_converged or failed;
        the worst case is then unbounded within tf), None where there are no trajectories to take
        it over; ``hitting_time_max_converged`` is the max over the converged ones only, and the
        mean and median are over the converged only (a trajectory that did not converge is counted,
        never averaged in). ``near_miss`` counts the ill-conditioned hitting times (see
        Solution.near_miss). to_dict() writes inf as null."""
        ht = self.hitting_time[self.converged]
        n = int(self.status.size)
        out: dict[str, int | float | None] = {
            "count": n,
            "converged": int(self.converged.sum()),
            "failed": int(self.failed.sum()),
            "not_converged": int((self.status == Status.NOT_CONVERGED).sum()),
            "near_miss": int(self.near_miss.sum()),
        }
        out["hitting_time_max"] = (float("inf") if ht.size < n else float(ht.max())) if n else None
        if ht.size:
            out.update(
                hitting_time_max_converged=float(ht.max()),
                hitting_time_mean=float(ht.mean()),
                hitting_time_median=float(np.median(ht)),
            )
        else:
            out.update(hitting_time_max_converged=None, hitting_time_mean=None, hitting_time_median=None)
        from ._summary import Summary, solution_lines

        return Summary(out, solution_lines(self, out))

    def __repr__(self) -> str:
        from ._summary import short_repr, solution_head, solution_repr_lines

        return short_repr("Solution", solution_head(self), solution_repr_lines(self))

    def _repr_html_(self) -> str:
        from ._summary import html_repr, solution_head

        s = self.summary()
        return html_repr(
            "Solution", solution_head(self), s.lines, {k: v for k, v in s.items() if v is not None}
        )

    def to_dict(self) -> dict:
        """A JSON-ready dict: per-trajectory lists (null where there is no number) and the config."""
        flat = lambda a: a.reshape((-1,) + a.shape[len(self.shape) :])  # noqa: E731
        return {
            "shape": list(self.shape),
            "hitting_time": _none_if_nan(flat(self.hitting_time)),
            "status": [str(s) for s in flat(self.status_names)],
            "final_state": _none_if_nan(flat(self.final_state)),
            "peak_control": _none_if_nan(flat(self.peak_control)),
            "peak_u": _none_if_nan(flat(self.peak_u)),
            "peak_v": _none_if_nan(flat(self.peak_v)),
            "effort": _none_if_nan(flat(self.effort)),
            "max_norm": _none_if_nan(flat(self.max_norm)),
            "near_miss": [bool(b) for b in flat(self.near_miss)],
            "entry_margin": _none_if_nan(flat(self.entry_margin)),
            "prior_margin": _none_if_nan(flat(self.prior_margin)),
            "summary": {
                k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                for k, v in self.summary().items()
            },
            "config": self.config,
        }

    def to_xarray(self, dims: tuple | None = None):
        """An xarray.Dataset in CF conventions (units, long names, status flags, global attributes
        with the config). A product=True batch has the dims ("ic", "k_u", "k_v", ...) for the axes
        along which one parameter varies, with that parameter as coordinate; ``dims`` names the
        batch axes explicitly instead. Parameters are coordinates."""
        import xarray as xr

        from ._cf import annotate, batch_coords

        n_ic = self.config.get("ic_ndim", 0) if self.config.get("product") else 0
        dims, coords = batch_coords(self.shape, self.params, self.initial_state, n_ic, dims)
        data = {
            "status": (dims, self.status.astype(np.int8)),
            "hitting_time": (dims, self.hitting_time),
            "initial_state": (dims + ("state",), self.initial_state),
            "final_state": (dims + ("state",), self.final_state),
            "max_norm": (dims, self.max_norm),
            "peak_u": (dims, self.peak_u),
            "peak_v": (dims, self.peak_v),
            "peak_control": (dims, self.peak_control),
            "effort": (dims, self.effort),
            "period_norms": (dims + ("period",), self.period_norms),
            "near_miss": (dims, self.near_miss),
            "entry_margin": (dims, self.entry_margin),
            "prior_margin": (dims, self.prior_margin),
            "horizon": (dims, self.horizon),
        }
        if self.states is not None:
            data["trajectory"] = (dims + ("sample", "state"), self.states)
            data["times"] = (dims + ("sample",), self.times)
        ds = xr.Dataset(
            data,
            coords={
                **coords,
                "state": ["x", "y", "z1", "z2", "z3"],
                "period": np.arange(1, self.period_norms.shape[-1] + 1),
            },
        )
        # netCDF attributes hold numbers and strings only: None and booleans are written as text
        ds.attrs.update(
            {
                k: (str(v) if v is None or isinstance(v, bool) else v)
                for k, v in self.config.items()
                if not isinstance(v, dict)
            }
        )
        return annotate(ds, title="rsjax.simulate: the closed loop (1) + (16)-(17)", config=self.config)

    def with_trajectory(self, index=0, points: int = 2000) -> Solution:
        """The trajectory ``index`` of the batch (a flat index or a tuple) as a one-trajectory
        Solution with about ``points`` stored states: this one where it kept them, else a rerun of
        that trajectory alone with storing. The rerun takes the same step and the same parameter
        path (scalar or per-lane) as the batch did, and storing changes no result, so it is the
        same trajectory."""
        idx = (
            ()
            if not self.shape
            else (np.unravel_index(index, self.shape) if np.ndim(index) == 0 else tuple(np.atleast_1d(index)))
        )
        if self.states is not None:
            return self if not self.shape else self._pick(idx)
        if self.tol is not None:
            raise ValueError(
                "store_every: a run with tol keeps no trajectory and chooses its step per "
                "trajectory; rerun with dt and Options(store_every=m) to plot one"
            )
        if self.rerun is None or self.tf is None or self.steps_per_period is None:
            raise ValueError(
                "with_trajectory: this Solution kept no trajectory and was not made by "
                "simulate, so it cannot rerun one"
            )
        from ._params import Params

        steps = self.tf * self.steps_per_period / float(np.asarray(self.params["T"])[idx])
        shared = self.options.share_params and all(
            np.all(np.asarray(v) == np.asarray(v).reshape(-1)[0]) for v in self.params.values()
        )
        # the batch's options at the batch's step (stiff_limit None resolves as it did for the
        # batch, a run with dt), storing; storing changes no result
        opts = dataclasses.replace(
            self.options,
            steps_per_period=self.steps_per_period,
            store_every=max(1, int(np.ceil(steps / points))),
            share_params=shared,
            devices=None,
        )
        p = Params(**{k: float(np.asarray(v)[idx]) for k, v in self.params.items()})
        return self.rerun(self.initial_state[idx], p, options=opts)

    def _pick(self, idx) -> Solution:
        """One trajectory of a stored batch, as a Solution of shape ()."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                out[f.name] = v[idx]
            elif f.name == "params":
                out[f.name] = {k: np.asarray(a)[idx] for k, a in v.items()}
            else:
                out[f.name] = v
        return Solution(**out)

    def controls(self):
        """(u, v) the closed loop applied along the stored trajectory: (16)-(17), which is the
        tracking law (13)-(14) before the hitting time and zero from it on. The switch latches, as
        the paper's text before Theorem 2 says ("as soon as the norm ... is less than eps at some
        time instant, the controllers will be set as the zero value"): the frozen state sits on
        the sphere |x^| = eps, where (16)-(17) evaluated afresh would switch the law back on."""
        if self.states is None:
            raise ValueError("store_every: the trajectory was not stored; rerun with Options(store_every=m)")
        import jax.numpy as jnp

        from ._laws import regulator
        from ._model import as_state
        from ._reference import reference_values

        P = {k: np.asarray(v)[..., None] for k, v in self.params.items()}
        assert self.reference is not None, "a Solution made by simulate keeps its reference"
        ref = reference_values(self.reference, jnp.asarray(self.times), P["M"], P["T"])
        s = as_state(jnp.asarray(self.states))
        u, v = regulator(s, ref, P["k_u"], P["k_v"], P["eps"])
        hit = np.asarray(self.hitting_time)[..., None]
        with np.errstate(invalid="ignore"):
            off = np.asarray(self.times) >= hit  # NaN hitting time (no entry): never off
        return np.where(off, 0.0, np.asarray(u)), np.where(off, 0.0, np.asarray(v))

    def plot(self, kind: str | None = None, index=0, ax=None):
        """Plot one stored trajectory (``index`` into the batch). kind None (default): a figure of
        three panels, the state (Fig. 1), log |x^(t)| against eps and the controls (Fig. 2),
        returned as the Figure. kind "state", "controls", "path" (Fig. 3, the contact point's x
        against y) or "norm" (log |x^(t)| and eps): one panel on ``ax``, returning the Axes.
        Small batches keep a coarse trajectory by default (Options.store_every)."""
        from ._plot._solution import plot_overview, plot_solution

        if kind is None:
            return plot_overview(self, index)
        return plot_solution(self, kind, index, ax)
