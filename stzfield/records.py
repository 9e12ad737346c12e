"""Measured records for ``fit``: read, check and write one experiment's time series.

A record is CSV or HDF5 with a time column ``t`` [s] and the friction ``mu`` [-] (shear
over normal stress), optionally the slip rate ``slip_rate`` [m/s] and the standard
deviation of each μ, ``sigma_mu`` [-]. Or it is a table of slip events: the time of each
stress peak ``t_peak`` [s], its friction ``mu_peak`` [-] and stress drop ``stress_drop``
[-], with their standard deviations ``sigma_t`` [s] and ``sigma_mu`` [-] (columns, or one
value each as metadata). A CSV file has one header row of names with their
units in brackets (``t [s],mu [-],slip_rate [m/s]``); lines starting with ``#`` before it
are metadata ``# key: value`` (the shipped synthetic records give ``scene``, ``true`` (the
parameters that made them), ``noise``, ``sigma_mu``). An HDF5 file holds one dataset per
column, each with a ``units`` attribute; a stzfield output file is a valid record.

Everything is checked when the record is read (``RecordError``, one line naming the
problem): known columns and units, numbers only (no NaN or inf), strictly increasing times
from t >= 0 (no duplicates), at least ``MIN_SAMPLES`` samples, |μ| <= 10 (a larger value is
a stress in Pa, not a stress ratio), positive standard deviations.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import RecordError

COLUMNS = {"t": "s", "mu": "-", "slip_rate": "m/s", "sigma_mu": "-"}
EVENT_COLUMNS = {"t_peak": "s", "mu_peak": "-", "stress_drop": "-", "sigma_t": "s",
                 "sigma_mu": "-"}
SAME_UNIT = {"-": ("-", "1", ""), "s": ("s",), "m/s": ("m/s", "m s-1", "m s^-1")}
MIN_SAMPLES = 10
SIGMA_MIN = 1e-12  # below this a σ of μ is below the model's own accuracy


@dataclass
class Record:
    """One experiment: ``t`` [s], ``mu`` [-], optionally ``slip_rate`` [m/s] and
    ``sigma_mu`` [-] (per sample), and the file's metadata."""

    t: np.ndarray | None
    mu: np.ndarray | None
    slip_rate: np.ndarray | None = None
    sigma_mu: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    path: str = ""
    events: dict | None = None  # an event table: t, mu, drop, sigma_t, sigma [s, -, -, s, -]

    def __len__(self):
        return self.t.size if self.events is None else self.events["t"].size


def shipped_records() -> Path:
    """The folder of the synthetic records that come with the package."""
    from .scene import shipped_scenes

    return shipped_scenes() / "records"


def record_path(name: str | Path) -> Path:
    """A record file, or the name of a shipped record (``stzfield fit --list``)."""
    path = Path(name)
    if path.exists():
        return path
    shipped = shipped_records() / f"{Path(name).stem}.csv"
    if not path.suffix and shipped.exists():
        return shipped
    raise RecordError(f"record '{name}': no such file (shipped records: "
                      f"{', '.join(sorted(p.stem for p in shipped_records().glob('*.csv')))})")


def read_record(name: str | Path) -> Record:
    """Read and check a record (module docstring): a CSV or HDF5 file or a shipped name."""
    path = record_path(name)
    try:
        if path.suffix.lower() in (".h5", ".hdf5"):
            cols, meta = _read_h5(path)
        else:
            cols, meta = _read_csv(path)
    except RecordError:
        raise
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise RecordError(f"record '{path}': cannot be read ({err})") from None
    return check_record(cols, meta, str(path))


def _unit_ok(unit: str, want: str) -> bool:
    return unit.strip() in SAME_UNIT[want]


def _read_csv(path: Path):
    meta, lines = {}, path.read_text(encoding="utf-8-sig").splitlines()  # a BOM (Excel)
    body = []
    for ln in lines:
        if ln.startswith("#") and not body:
            key, sep, value = ln[1:].partition(":")
            if sep:
                meta[key.strip()] = value.strip()
        elif ln.strip():
            body.append(ln)
    if not body:
        raise RecordError(f"record '{path}': no header row and no data")
    rows = list(csv.reader(io.StringIO("\n".join(body))))
    names, units = [], []
    for head in rows[0]:
        name, _, unit = head.strip().partition("[")
        if not unit.endswith("]"):
            raise RecordError(f"record '{path}': column '{head.strip()}' has no unit in "
                              f"brackets (write e.g. 't [s]')")
        if name.strip() in names:
            raise RecordError(f"record '{path}': column '{name.strip()}' appears twice")
        names.append(name.strip())
        units.append(unit[:-1])
    cols = {}
    for j, (name, unit) in enumerate(zip(names, units)):
        vals = []
        for i, row in enumerate(rows[1:], start=2):
            if len(row) != len(names):
                raise RecordError(f"record '{path}': line {i} of the table has {len(row)} "
                                  f"values, the header {len(names)}")
            try:
                vals.append(float(row[j]))
            except ValueError:
                raise RecordError(f"record '{path}': column '{name}', line {i} of the table: "
                                  f"{row[j]!r} is not a number") from None
        cols[name] = (np.array(vals), unit)
    return cols, meta


def _read_h5(path: Path):
    import h5py

    from .errors import OutputError
    from .output import UNITS, read_output

    cols, meta = {}, {}
    try:  # a stzfield output: its samples as the checkpoint vouches for them (a killed file
        d = read_output(path)  # is repaired first, as by info)
    except OutputError:
        d = None  # any other HDF5 file: its datasets, below
    if d is not None:
        cols = {name: (np.asarray(d[name], dtype=float), UNITS[name])
                for name in ("t", "mu", "slip_rate")}
        meta = {"scene_toml": d["attrs"]["scene"],
                "scene_name": d["attrs"].get("scene_name", "")}
        return cols, meta
    with h5py.File(path, "r") as f:
        for name in {**COLUMNS, **EVENT_COLUMNS}:
            if name in f:
                ds = f[name]
                if not isinstance(ds, h5py.Dataset) or ds.dtype.kind not in "fiu":
                    raise RecordError(f"record '{path}': '{name}' is not a numeric dataset")
                unit = ds.attrs.get("units", None)
                if unit is None:
                    raise RecordError(f"record '{path}': dataset '{name}' has no 'units' "
                                      "attribute")
                unit = unit.decode() if isinstance(unit, bytes) else str(unit)
                cols[name] = (np.asarray(ds[()], dtype=float), unit)
        for k, v in f.attrs.items():
            v = v.decode() if isinstance(v, bytes) else v
            if not isinstance(v, str):
                continue
            if k == "scene" and "\n" in v:  # a stzfield output: its own scene, as TOML
                meta["scene_toml"] = v
            elif k in ("scene", "scene_name", "true", "noise", "sigma_mu", "sigma_t"):
                meta[k] = v
    return cols, meta


def check_record(cols: dict, meta: dict | None = None, path: str = "record") -> Record:
    """A ``Record`` from {name: (values, unit)} after every check of the module docstring."""
    where = f"record '{path}'"
    kinds = EVENT_COLUMNS if "t_peak" in cols else COLUMNS
    unknown = [n for n in cols if n not in kinds]
    if unknown:
        raise RecordError(f"{where}: unknown column '{unknown[0]}'; allowed: "
                          + ", ".join(f"{k} [{u}]" for k, u in COLUMNS.items())
                          + "; or an event table: "
                          + ", ".join(f"{k} [{u}]" for k, u in EVENT_COLUMNS.items()))
    for need in ("t_peak", "mu_peak", "stress_drop") if kinds is EVENT_COLUMNS else ("t", "mu"):
        if need not in cols:
            raise RecordError(f"{where}: no '{need}' column ({need} [{kinds[need]}] is "
                              "required)")
    for name, (vals, unit) in cols.items():
        if not _unit_ok(unit, kinds[name]):
            hint = " (a shear stress is not a record column: divide it by the normal stress)" \
                if name == "mu" else ""
            raise RecordError(f"{where}: column '{name}' is in [{unit}], expected "
                              f"[{kinds[name]}]{hint}")
        if vals.ndim != 1:
            raise RecordError(f"{where}: column '{name}' is not one-dimensional")
        bad = np.flatnonzero(~np.isfinite(vals))
        if bad.size:
            raise RecordError(f"{where}: column '{name}' sample {bad[0]} is {float(vals[bad[0]])!r} "
                              f"({bad.size} non-finite values); remove or fill them")
    sizes = {n: v.size for n, (v, _) in cols.items()}
    if len(set(sizes.values())) > 1:
        raise RecordError(f"{where}: columns of different lengths {sizes}")
    if kinds is EVENT_COLUMNS:
        return _event_table(cols, dict(meta or {}), path)
    t, mu = cols["t"][0], cols["mu"][0]
    if t.size < MIN_SAMPLES:
        raise RecordError(f"{where}: {t.size} samples; a record needs at least {MIN_SAMPLES}")
    if t[0] < 0:
        raise RecordError(f"{where}: t[0] = {float(t[0])!r} s; times start at t >= 0 (the start of "
                          "the scene's run)")
    dt = np.diff(t)
    if np.any(dt == 0):
        i = int(np.flatnonzero(dt == 0)[0])
        raise RecordError(f"{where}: duplicate time t = {float(t[i])!r} s (samples {i} and {i + 1})")
    if np.any(dt < 0):
        i = int(np.flatnonzero(dt < 0)[0])
        raise RecordError(f"{where}: times are not sorted: t[{i + 1}] = {float(t[i + 1])!r} s comes "
                          f"after t[{i}] = {float(t[i])!r} s")
    if np.abs(mu).max() > 10:
        raise RecordError(f"{where}: |mu| reaches {np.abs(mu).max():.4g}; mu is the stress "
                          "ratio [-] (shear / normal stress), not a stress in Pa")
    rec = Record(t, mu, meta=dict(meta or {}), path=path)
    if "slip_rate" in cols:
        rec.slip_rate = cols["slip_rate"][0]
    if "sigma_mu" in cols:
        vals = cols["sigma_mu"][0]
        if np.any(vals < SIGMA_MIN):
            i = int(np.flatnonzero(vals < SIGMA_MIN)[0])
            raise RecordError(f"{where}: column 'sigma_mu' sample {i} is {float(vals[i])!r}; a "
                              f"standard deviation of μ must be >= {SIGMA_MIN:g}")
        rec.sigma_mu = vals
        _given_once(where, "sigma_mu", vals, rec.meta)
    meta = rec.meta
    if rec.sigma_mu is None and "sigma_mu" in meta:
        try:
            s = float(meta["sigma_mu"])
        except ValueError:
            s = math.nan
        if not (math.isfinite(s) and s >= SIGMA_MIN):
            raise RecordError(f"{where}: metadata sigma_mu = {meta['sigma_mu']!r}: must be a "
                              f"number >= {SIGMA_MIN:g}")
        rec.sigma_mu = np.full(t.size, s)
    return rec


def write_record(path, t, mu, slip_rate=None, sigma_mu=None, meta=None) -> Path:
    """Write a CSV record (the format ``read_record`` reads), metadata first."""
    return _write(path, {"t": t, "mu": mu, "slip_rate": slip_rate, "sigma_mu": sigma_mu},
                  COLUMNS, meta)


def write_event_table(path, t_peak, mu_peak, stress_drop, sigma_t=None, sigma_mu=None,
                      meta=None) -> Path:
    """Write a CSV event table (σ as columns, or given in ``meta``)."""
    return _write(path, {"t_peak": t_peak, "mu_peak": mu_peak, "stress_drop": stress_drop,
                         "sigma_t": sigma_t, "sigma_mu": sigma_mu}, EVENT_COLUMNS, meta)


def _write(path, cols, units, meta) -> Path:
    path = Path(path)
    cols = {k: np.asarray(v, dtype=float) for k, v in cols.items() if v is not None}
    lines = [f"# {k}: {v}" for k, v in (meta or {}).items()]
    lines.append(",".join(f"{k} [{units[k]}]" for k in cols))
    for row in zip(*cols.values()):
        lines.append(",".join(repr(float(x)) for x in row))
    path.write_text("\n".join(lines) + "\n")
    return path


def _given_once(where, name, column, meta):
    """RecordError if ``name`` is both a column and metadata with another value (beyond
    1e-6 relative: a float32 column of the metadata's value is the same)."""
    if name not in meta:
        return
    try:
        same = bool(np.allclose(column, float(meta[name]), rtol=1e-6, atol=0.0))
    except ValueError:
        same = False
    if not same:
        raise RecordError(f"{where}: {name} is given twice, as metadata '# {name}: "
                          f"{meta[name]}' and as a column (from {column.min():.4g} to "
                          f"{column.max():.4g}); keep one")


def _event_table(cols, meta, path) -> Record:
    where = f"record '{path}'"
    t, mu, drop = (cols[k][0] for k in ("t_peak", "mu_peak", "stress_drop"))
    if t.size < 1:
        raise RecordError(f"{where}: an event table needs at least one event")
    if t[0] < 0 or np.any(np.diff(t) <= 0):
        raise RecordError(f"{where}: t_peak must increase strictly from t >= 0 (one row per "
                          "event, in order)")
    if np.any(drop <= 0):
        i = int(np.flatnonzero(drop <= 0)[0])
        raise RecordError(f"{where}: stress_drop of event {i} is {float(drop[i])!r}; a drop "
                          "is > 0")
    if np.abs(mu).max() > 10:
        raise RecordError(f"{where}: |mu_peak| reaches {np.abs(mu).max():.4g}; mu is the stress "
                          "ratio [-], not a stress in Pa")
    sig = {}
    for name in ("sigma_t", "sigma_mu"):
        if name in cols:
            vals = cols[name][0]
            _given_once(where, name, vals, meta)
        elif name in meta:
            try:
                vals = np.full(t.size, float(meta[name]))
            except ValueError:
                vals = np.full(t.size, math.nan)
        else:
            raise RecordError(f"{where}: an event table needs {name} [{EVENT_COLUMNS[name]}], "
                              f"a column or '# {name}: value' metadata (the misfit weighs times "
                              "against frictions by them)")
        floor = SIGMA_MIN if name == "sigma_mu" else 1e-15
        if not np.all(np.isfinite(vals) & (vals >= floor)):
            raise RecordError(f"{where}: {name} must be a number >= {floor:g}")
        sig[name] = vals
    ev = {"t": t, "mu": mu, "drop": drop, "sigma_t": sig["sigma_t"], "sigma": sig["sigma_mu"]}
    return Record(None, None, meta=meta, path=path, events=ev)
