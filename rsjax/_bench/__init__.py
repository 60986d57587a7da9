"""``rsjax bench``: the standard throughput case for rsjax and the tools people would use instead,
all measured in one run on one machine. Each contender runs in its own subprocess, so its compile
time and peak resident memory are its own.

Standard case: 4096 initial conditions uniform on the unit sphere of R^5 (seeded), the paper's
parameters (18), RK4 at dt = 0.01 over 300 s, hitting times recorded. Work = N * tf / dt
trajectory-steps, counted whether or not a trajectory has converged.
"""

from ._cases import machine, standard_case
from ._run import bench, format_table, list_rows

__all__ = ["bench", "format_table", "list_rows", "machine", "standard_case"]
