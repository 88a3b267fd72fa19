"""`coop export`: a run's record as CSV files, one per recorded field, for other tools.

Each file `<field>.csv` (a '/' in the field name becomes '_': q/1 -> q_1.csv) has a header
line and one row per step: the step k, the time t [s], then the field's components, flattened
in C order and named after their index (per agent: the agent id first). Floats are written
with 17 significant digits, so they read back to the recorded float64 exactly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coop.results.record import field_axis
from coop.results.rundir import Run

CSV_DIR = "csv"


def _columns(run: Run, name: str, shape: tuple[int, ...]) -> list[str]:
    if not shape:
        return [name]
    axis = field_axis(name)
    cols = []
    for idx in np.ndindex(*shape):
        rest = "".join(f"[{j}]" for j in idx[1:])
        if axis == "agent":
            cols.append(f"{name}[agent{run.ids[idx[0]]}]{rest}")
        elif axis == "link":
            j, i = run.header.links[idx[0]]
            cols.append(f"{name}[{j}->{i}]{rest}")
        else:
            cols.append(f"{name}[{idx[0]}]{rest}")
    return cols


def export_csv(run: Run, out: Path | None = None) -> list[Path]:
    """Write every field of `run` as CSV under out (default: <run dir>/csv); return the files."""
    out = Path(out) if out is not None else run.path / CSV_DIR
    out.mkdir(parents=True, exist_ok=True)
    k = run["k"].reshape(-1, 1).astype(float)
    t = run.t.reshape(-1, 1)
    paths = []
    for spec in run.header.fields:
        if spec.name in ("k", "t"):
            continue
        a = run[spec.name].reshape(run.n, -1)
        table = np.hstack([k, t, a.astype(float)])
        path = out / f"{spec.name.replace('/', '_')}.csv"
        header = ",".join(["k", "t"] + _columns(run, spec.name, spec.shape))
        fmt = ["%d", "%.17g"] + (
            ["%d"] * a.shape[1] if a.dtype.kind == "i" else ["%.17g"] * a.shape[1]
        )
        np.savetxt(path, table, delimiter=",", header=header, comments="", fmt=fmt)
        paths.append(path)
    return paths
