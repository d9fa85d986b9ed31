"""Readers of an evaluation's outputs (``tandem eval --out DIR``).

Pure Python (json, csv, numpy): the files are small and their formats
are the CLI's, documented in the README.
"""

from __future__ import annotations

import csv
import json
import os
from typing import Any, Dict, List, Sequence, Union

import numpy as np

PathLike = Union[str, "os.PathLike[str]"]

#: ``runs.csv``: one row per (strategy, steady-state run).
RUNS_COLUMNS = (
    "strategy",
    "run",
    "mean_cost",
    "mean_gamma_deg",
    "mean_rho1",
    "mean_rho2",
    "over_threshold",
    "max_cost",
)
_INT_COLUMNS = {"run", "step", "over_threshold", "runs", "steps_per_run"}
_STR_COLUMNS = {"strategy", "name", "reference", "baseline"}

_STRATEGY_FIELDS = (
    "name",
    "runs",
    "steps_per_run",
    "mean",
    "std",
    "se",
    "p50_step",
    "p98_step",
    "over_threshold_freq",
    "mean_gamma_deg",
    "mean_rho1",
    "mean_rho2",
)
_PAIRED_FIELDS = ("reference", "baseline", "runs", "mean", "se")


def _file(path: PathLike, name: str) -> str:
    """``path`` itself, or ``path/name`` when ``path`` is a directory."""
    p = os.fspath(path)
    if os.path.isdir(p):
        p = os.path.join(p, name)
    if not os.path.isfile(p):
        raise FileNotFoundError(f"{p}: no such file (expected the {name} of `tandem eval --out DIR`)")
    return p


def _column(name: str, values: Sequence[Any], where: str) -> np.ndarray:
    if name in _STR_COLUMNS:
        return np.asarray([str(v) for v in values], dtype=str)
    kind = np.int64 if name in _INT_COLUMNS else np.float64
    out = np.empty(len(values), dtype=kind)
    for i, v in enumerate(values):
        try:
            out[i] = kind(v) if not isinstance(v, str) else (int(v) if kind is np.int64 else float(v))
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"{where}: row {i} {name} = {v!r} is not a number") from None
    return out


def _records(items: Any, fields: Sequence[str], where: str) -> Dict[str, np.ndarray]:
    if not isinstance(items, list):
        raise ValueError(f"{where}: expected a list, got {type(items).__name__}")
    for i, x in enumerate(items):
        if not isinstance(x, dict):
            raise ValueError(f"{where}[{i}]: expected an object")
        for f in fields:
            if f not in x:
                raise ValueError(f"{where}[{i}]: field `{f}` is missing")
    return {f: _column(f, [x[f] for x in items], where) for f in fields}


def read_summary(path: PathLike) -> Dict[str, Any]:
    """Reads ``summary.json`` (``path`` is the file or the eval directory).

    Returns a dict: ``strategies`` (columns ``name``, ``runs``, ``mean``,
    ``std``, ``se``, ``p50_step``, ``p98_step``, ``over_threshold_freq``,
    ``mean_gamma_deg``, ``mean_rho1``, ``mean_rho2``, ``steps_per_run``,
    as numpy arrays: ``pandas.DataFrame(s["strategies"])`` is the table),
    ``paired`` and ``vs_reference`` (columns ``reference``, ``baseline``,
    ``runs``, ``mean``, ``se``: paired differences of the time-averaged
    cost, m^2), ``reference`` (the decoupled reference's name or None),
    ``plan`` (the protocol: seed, runs, steps, ...) and ``labels`` (job,
    policy digest, ...) as plain dicts.
    """
    p = _file(path, "summary.json")
    try:
        with open(p, "rb") as f:
            raw = json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: not valid JSON: {e}") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{p}: expected a JSON object")
    for key in ("strategies", "paired", "plan", "labels"):
        if key not in raw:
            raise ValueError(f"{p}: field `{key}` is missing (not a tandem eval summary)")
    return {
        "strategies": _records(raw["strategies"], _STRATEGY_FIELDS, f"{p}: strategies"),
        "paired": _records(raw["paired"], _PAIRED_FIELDS, f"{p}: paired"),
        "vs_reference": _records(raw.get("vs_reference", []), _PAIRED_FIELDS, f"{p}: vs_reference"),
        "reference": raw.get("reference"),
        "plan": dict(raw["plan"]),
        "labels": dict(raw["labels"]),
    }


def read_table(path: PathLike, columns: Sequence[str] = ()) -> Dict[str, np.ndarray]:
    """Reads a CSV written by ``tandem eval`` or ``tandem simulate`` into a
    dict of numpy arrays, one per column (``strategy`` as str; ``run``,
    ``step`` and ``over_threshold`` as int64; the rest float64). With
    ``columns``, the header must be exactly those."""
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise FileNotFoundError(f"{p}: no such file")
    with open(p, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise ValueError(f"{p}: empty file (no header)")
    header = rows[0]
    if columns and tuple(header) != tuple(columns):
        raise ValueError(f"{p}: header {','.join(header)} is not {','.join(columns)}")
    for i, r in enumerate(rows[1:], start=2):
        if len(r) != len(header):
            raise ValueError(f"{p}, line {i}: {len(r)} fields, the header has {len(header)}")
    body: List[List[str]] = rows[1:]
    return {name: _column(name, [r[j] for r in body], p) for j, name in enumerate(header)}


def read_runs(path: PathLike) -> Dict[str, np.ndarray]:
    """Reads ``runs.csv`` (``path`` is the file or the eval directory): one
    row per (strategy, steady-state run) with columns ``strategy``, ``run``,
    ``mean_cost`` (m^2), ``mean_gamma_deg``, ``mean_rho1``, ``mean_rho2``
    (m), ``over_threshold`` (steps above the threshold) and ``max_cost``,
    as numpy arrays (``pandas.DataFrame(tandem.read_runs(d))``)."""
    return read_table(_file(path, "runs.csv"), RUNS_COLUMNS)
