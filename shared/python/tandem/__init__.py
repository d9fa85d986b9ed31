"""Tandem for Python: trained two-UAV coordination policies, the fused
geolocation cost and closed-loop runs on numpy arrays, and readers of an
evaluation's outputs.

    >>> import tandem
    >>> p = tandem.Policy.load("quick.tdp")
    >>> p.decide([[60, 10, -90, 0, -20, 70, 45, 15, 8.5]])   # (n, 2) roll setpoints, deg
    >>> c = tandem.Controller.load("rollout.bundle")          # any deployment file
    >>> c.decide([[60, 10, -90, 0, -20, 70, 45, 15, 8.5]], first_seq=7)

State rows are ``x1, y1, psi1, r1, x2, y2, psi2, r2, v`` (``STATE_FIELDS``),
as ``tandem policy query --state`` takes them. Bad inputs raise ValueError
or TypeError naming the argument, row and field; missing files raise
FileNotFoundError.
"""

from ._native import STATE_FIELDS, Controller, DomainWarning, Policy, __version__, cost, simulate
from ._io import read_runs, read_summary, read_table

__all__ = [
    "STATE_FIELDS",
    "Controller",
    "DomainWarning",
    "Policy",
    "cost",
    "simulate",
    "read_runs",
    "read_summary",
    "read_table",
    "__version__",
]
