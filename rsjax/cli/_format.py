"""Text output, one formatter per subcommand: each returns the lines to print. A result's lines are
its ``summary()`` (rsjax._summary makes them, once), so the CLI prints what ``print(res.summary())``
prints in Python; only the paper reproduction and the --dry-run plan are formatted here. Times are
printed to 0.1 ms, rates to 6 digits: what the integration resolves."""

from __future__ import annotations


def paper(res) -> list:
    out = [
        f"hitting time: {res['hitting_time']:.6f} s ({res['status']})",
        "final state:  (" + ", ".join(f"{v:.6f}" for v in res["final_state"]) + ")",
        f"|final state| = {res['final_norm']:.6f}, peak |u| = {res['peak_u']:.4f}, "
        f"peak |v| = {res['peak_v']:.4f}",
    ]
    return out + [f"figure: {p}" for p in res["figures"]]


def simulate(sol) -> list:
    """The summary's lines, whose count of the trajectories not listed says where they are in
    Python (to_dict()): here, the flags that write them all."""
    from .._summary import MORE_WHERE

    return [ln.replace(MORE_WHERE, "every one with --json or --out FILE") for ln in sol.summary().lines]


def floquet(f) -> list:
    return f.summary().lines


def settle(res) -> list:
    return res.summary().lines


def settle_surface(surf) -> list:
    return surf.summary().lines


def sweep(land, path) -> list:
    """``wrote PATH`` beside the landscape's summary (rsjax.Landscape.summary)."""
    return [f"wrote {path}"] + land.summary().lines


def grad(res) -> list:
    return res.summary().lines


def tune(res) -> list:
    return res.summary().lines


def plan(p) -> list:
    step = f"dt {p.dt:g} s, {p.steps_per_period} steps per period" if p.tol is None else f"tol {p.tol:g} s"
    return [
        f"plan: {p.trajectories} trajectories (batch {tuple(p.batch_shape)}) to tf = {p.tf:g} s; {step}",
        f"  at most {p.steps_max} steps per trajectory; {p.device_calls or 'tol-chosen'} device call(s) "
        f"on {p.devices} device(s)",
        f"  memory about {p.memory_bytes / 2**20:.1f} MiB ({p.recorded_periods} recorded periods, "
        f"{p.stored_states} stored states per trajectory); nothing was run (--dry-run)",
    ]
