"""HDF5 output: one file per run, written incrementally, truthful about how far it got.

Layout (SI units; each dataset carries a ``units`` attribute):

    t          [s]        (nt,)      sample times
    mu         [-]        (nt,)      stress ratio μ = s/p
    slip_rate  [m/s]      (nt,)      h ⟨γ̇pl⟩
    slip       [m]        (nt,)      ∫ slip_rate dt (integrated with the state)
    z          [m]        (nz,)      cell centres across the layer
    dz         [m]        (nz,)      cell widths (h/N on a uniform grid; ``layout``)
    chi        [-]        (nt, nz)   compactivity χ(z, t)         (chi and gamma_pl: chunked,
    gamma_pl   [1/s]      (nt, nz)   plastic strain rate γ̇pl(z, t)  shuffle + gzip 4; rows
                                     of NaN where output.profile_dt kept the scalars only)
    rho_profile [-]       (nz,)      ρ_w f(z);  rho_factor [-] (nt,): g(t);
                                     ρ(z, t) = rho_profile · rho_factor
    p          [Pa]       (nt,)      normal stress p(t) (shear stress μp; at a step the
                                     sample at its time holds the state before it)
    band_center [m], band_width [m], localization_index [-], peak_to_mean [-]   (nt,)
                                     localization diagnostics of γ̇pl(z) (``diagnostics``)
    z_edges    [m]        (nt, nz+1) grid.spacing = 'moving' only: the cell edges z_0 = 0 …
                                     z_N = h of each sample (cell i of chi and gamma_pl lies
                                     between z_edges[:, i] and z_edges[:, i + 1]; z and dz hold
                                     the N uniform cells the mesh starts from)
    checkpoint [mixed]    (2, K + ny)  the integrator's exact state y (ny = nz + 2, 2 nz + 1 on
                                     a moving mesh), two CRC-checked slots written alternately
                                     (``Checkpoint``)
    attrs: stzfield_format, scene (full scene as TOML, defaults filled in), scene_name,
           tables (JSON: path, sha256 and text of every table file the scene reads),
           version, dependencies (JSON of library versions), status, error,
           t_reached [s], solver_* statistics (steps, rejected, nfev, njev, nlu, nsolve,
           wall_time [s], method; ``read_output`` gives those of the last checkpoint for a
           file without them: running, killed, or whose final attributes found no room).

Status: 'running' while a live process writes the file (it holds the writer lock,
``lock``); 'complete' only when the integrator reached loading.duration; 'interrupted'
(SIGINT, SIGTERM, a wall-time limit) and 'failed' (solver or write error) when the run
stopped early and said so; 'killed' when the writer vanished without a word (SIGKILL, a
crash): its status still reads 'running' but nobody holds the lock. Every state but
'complete' can be resumed from the checkpoint, exactly.

The file is written in HDF5 SWMR mode and flushed (samples, then the checkpoint) about
once a second, so it stays consistent if the process is killed at any moment. A killed
file opens only as a SWMR reader; ``read_output`` repairs it (a plain copy, status
'killed') so that plain h5py and xarray open it afterwards.
"""

from __future__ import annotations

import functools
import json
import math
import os
import threading
import time
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path

import h5py
import numpy as np

from . import diagnostics
from ._version import __version__
from .errors import OutputError
from .h5safe import check_hdf5, open_read
from .lock import WriterLock, is_locked

FORMAT = 2
UNITS = {"t": "s", "mu": "1", "slip_rate": "m/s", "slip": "m", "z": "m", "chi": "1", "z_edges": "m",
         "gamma_pl": "1/s", "rho_profile": "1", "dz": "m", "rho_factor": "1", "p": "Pa",
         **diagnostics.UNITS}
SERIES = ("t", "mu", "slip_rate", "slip", "rho_factor", "p", *diagnostics.NAMES)
LONG_NAMES = {
    "t": "time", "z": "position across the layer (cell centre)", "dz": "cell width", "mu": "stress ratio s/p",
    "slip_rate": "slip rate h <gamma_pl>", "slip": "slip", "chi": "compactivity chi(z, t)",
    "gamma_pl": "plastic strain rate gamma_pl(z, t)", "rho_profile": "vibration intensity "
    "rho_w f(z)", "rho_factor": "vibration schedule g(t)", "p": "normal stress p(t)", "band_center": "band centre",
    "band_width": "band width (FWHM of |gamma_pl|)", "localization_index": "localization "
    "index (smallest fraction of the layer with 90 % of the plastic rate)",
    "peak_to_mean": "max |gamma_pl| / mean |gamma_pl|", "checkpoint": "integrator checkpoint",
    "z_edges": "cell edges of the moving mesh", "node": "index of a cell edge"}


def _dimensions(f):
    """t and z (and the checkpoint's slot and entry) as HDF5 dimension scales attached to
    every dataset: the netCDF-4 layout, so xarray and netCDF tools see coordinates."""
    scales = [name for name in ("t", "z", "slot", "entry", "node") if name in f]
    for name in scales:
        f[name].make_scale(name)
    for name, ds in f.items():
        if name in scales:
            continue
        dims = {"checkpoint": ("slot", "entry"), "z_edges": ("t", "node")}.get(name) or (
            ("t", "z") if ds.ndim == 2 else ("z",) if name in PROFILES else ("t",))
        for axis, dim in enumerate(dims):
            ds.dims[axis].attach_scale(f[dim])
        ds.attrs.setdefault("long_name", LONG_NAMES.get(name, name))
    for name in ("t", "z"):
        f[name].attrs["long_name"] = LONG_NAMES[name]
FIELDS = ("chi", "gamma_pl")
PROFILES = ("rho_profile", "dz")  # one value per cell, fixed in time
# χ(z, t) and γ̇pl(z, t) are stored with byte shuffling and gzip level 4, lossless and read by
# any HDF5 reader (h5py, xarray, netCDF): 4-5 times smaller on band runs (docs/output.md)
COMPRESSION = {"compression": "gzip", "compression_opts": 4, "shuffle": True}
CHUNK_VALUES = 65536  # values per chunk of χ(z, t) and γ̇pl(z, t) (at most 1024 rows)
STATS = ("steps", "rejected", "nfev", "njev", "nlu", "nsolve", "wall_time")
SAMPLER_SLOTS = ("sample_k", "sample_last_t", "sample_last_mu", "sample_last_lr",
                 "sample_end_slope", "sample_end_trend")
SLOTS = ("seq", "crc", "n_samples", "t", "h_next", *SAMPLER_SLOTS, "status", *STATS)
STATUS_CODES = {"running": 0, "complete": 1, "failed": 2, "interrupted": 3}
LARGE_BYTES = 2e9  # refuse runs whose output is estimated above this unless allowed


@functools.cache  # importlib.metadata took 13 ms per run
def _dependency_versions() -> str:
    """Versions of the libraries that shape the numbers (JSON), for reproducing a run."""
    import platform
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for name in ("numpy", "scipy", "numba", "py-pde", "h5py", "scikit-sundae"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return json.dumps(out)


@dataclass
class Checkpoint:
    """Everything a run needs to continue exactly where it stopped.

    t [s], y = [χ, μ, slip]; h_next [s]: the integrator's next step size (NaN: choose
    one); sampler = ``sampling.Sampler.state`` (next regular index; time, μ and log10 slip
    rate of the last sample; how μ' of the last step ends); n_samples: samples
    stored up to this state; stats: solver counters.
    """

    t: float
    y: np.ndarray
    h_next: float = math.nan
    sampler: tuple = (1, 0.0, math.nan, math.nan, math.nan, math.nan)
    n_samples: int = 0
    stats: dict = field(default_factory=dict)
    status: str = "running"

    def row(self, seq: int) -> np.ndarray:
        head = [seq, 0.0, self.n_samples, self.t, self.h_next, *self.sampler,
                STATUS_CODES[self.status], *(float(self.stats.get(k, 0)) for k in STATS)]
        row = np.r_[np.array(head, dtype=float), self.y]
        row[1] = zlib.crc32(row.tobytes())
        return row

    @classmethod
    def from_rows(cls, rows: np.ndarray, slots=SLOTS) -> tuple["Checkpoint", int] | None:
        """The valid slot with the highest sequence number, or None; ``slots``: the names of
        the row's leading entries as the file lists them (files of 0.3.0 and before lack
        the last two sampler entries: they read as NaN)."""
        best = None
        for row in rows:
            check = row.copy()
            check[1] = 0.0
            if np.isfinite(row[0]) and row[1] == zlib.crc32(check.tobytes()):
                if best is None or row[0] > best[0]:
                    best = row
        if best is None:
            return None
        s = dict(zip(slots, best[: len(slots)]))
        status = {v: k for k, v in STATUS_CODES.items()}[int(s["status"])]
        ck = cls(t=s["t"], y=best[len(slots):].copy(), h_next=s["h_next"],
                 sampler=(int(s["sample_k"]), *(s.get(k, math.nan) for k in SAMPLER_SLOTS[1:])),
                 n_samples=int(s["n_samples"]), status=status,
                 stats={k: s[k] if k == "wall_time" else int(s[k]) for k in STATS})
        return ck, int(s["seq"])


def _changed_settings(old_toml, new_toml) -> dict:
    """{key: [old, new]} of the resumable keys (solver, sampling) a resume changed."""
    import tomllib

    from .runner import RESUMABLE

    old, new = tomllib.loads(old_toml), tomllib.loads(new_toml)

    def value(scene, key):
        section, name = key.split(".")
        return scene.get(section, {}).get(name)

    return {k: [value(old, k), value(new, k)] for k in RESUMABLE
            if value(old, k) != value(new, k)}


def resume_note(attrs) -> str:
    """Comment lines for a scene's TOML: where a resume changed a setting of the run."""
    try:
        resumes = json.loads(attrs.get("resumes", "[]") or "[]")
    except ValueError:
        return ""
    lines = [f"# resumed at t = {r['t']:.9g} s with " + ", ".join(
        f"{k} {a!r} -> {b!r}" for k, (a, b) in r["changed"].items())
        for r in resumes if r.get("changed")]
    if lines:
        lines.append("# (the scene below holds the settings after the last change)")
    return "".join(line + "\n" for line in lines)


class OutputWriter:
    """Appends samples to the HDF5 file of one run and keeps its checkpoint current.

    ``append`` buffers a sample; ``flush(checkpoint)`` writes the buffered samples, then
    the checkpoint (call ``flush_due()`` to ask whether a second has passed); ``finish``
    writes the final status. ``resume=OLD`` copies the first ``checkpoint.n_samples``
    samples of the file OLD (usually the same path) and continues it.
    """

    stream = True  # write samples in a writer thread (_stream)

    def __init__(self, path, scene, model, rho_profile, attrs=None, resume=None,
                 flush_seconds=1.0, max_buffer_bytes=32e6):
        self.path = Path(path)
        self.layout = model.layout
        self.moving = getattr(model.layout, "moving", False)
        self.fields = FIELDS + (("z_edges",) if self.moving else ())
        self.p0 = scene["loading.p"]
        self.n = n = model.n
        self.h = model.h
        self.flush_seconds = flush_seconds
        self.max_rows = max(1, int(max_buffer_bytes // (8 * ((3 if self.moving else 2) * n + 12))))
        self.buf: list = []  # sampled rows not yet in a block
        self.blocks: list = []  # (t, Y, G, g, p, profile) arrays, in order
        self.nblock = 0  # rows in blocks
        self.last_flush = time.monotonic()
        self.chunk_rows = max(1, min(1024, CHUNK_VALUES // n))  # one chunk of the profiles
        self._job = None  # the block being written by a writer thread (see _stream)
        self.seq = 0
        self.t_reached = 0.0
        self.written: Checkpoint | None = None  # the last checkpoint on disk
        self.closed = False
        _silence_h5py()
        self.errors_seen = len(H5PY_ERRORS)
        # The file is built under a hidden name and moved into place once it holds its
        # first checkpoint (a resumed run: the copied samples), so a kill while it is
        # being made leaves no half-made file at the path (and a killed SWMR file cannot
        # be reopened for writing anyway).
        target = self.path.with_name(f".{self.path.name}.new")
        self._pending = target
        try:
            self.f = f = h5py.File(target, "w", libver="latest")
        except OSError as err:
            raise OutputError(f"cannot create '{target}': {_reason(err)}") from None
        try:
            for name in SERIES:
                f.create_dataset(name, (0,), maxshape=(None,), chunks=(1024,), dtype="f8")
            for name in self.fields:
                m = n + 1 if name == "z_edges" else n
                f.create_dataset(name, (0, m), maxshape=(None, m), dtype="f8",
                                 chunks=(self.chunk_rows, m), **COMPRESSION)
            start = model.layer.layout if self.moving else model.layout  # a mesh's first cells
            f["z"], f["dz"] = start.z, start.dz
            f["rho_profile"] = rho_profile
            if self.moving:
                f["node"] = np.arange(n + 1)
            for name, unit in UNITS.items():
                if name in f:
                    f[name].attrs["units"] = unit
            width = len(SLOTS) + model.layout.size
            ck = f.create_dataset("checkpoint", data=np.full((2, width), np.nan))
            ck.attrs["slots"] = ",".join(SLOTS)
            ck.attrs["units"] = "see stzfield.output.Checkpoint"
            f["slot"] = np.arange(2)
            f["entry"] = np.arange(width)
            _dimensions(f)
            # Held open rather than looked up by name at each write (f.close() closes them).
            self.ds = {name: f[name] for name in (*SERIES, *self.fields, "checkpoint")}
            f.attrs.update({"stzfield_format": FORMAT, "scene": scene.to_toml(),
                            "scene_name": scene.name, "version": __version__,
                            "dependencies": _dependency_versions(), "status": "running",
                            "error": "", **(attrs or {})})
            self.count = 0
            if resume is not None:
                self._copy(resume)
            f.flush()
        except (OSError, OutputError) as err:
            f.close()
            target.unlink(missing_ok=True)
            if isinstance(err, OutputError):
                raise
            raise OutputError(f"cannot write '{target}': {_reason(err)}") from None
        if resume is not None:
            self._publish()

    def _publish(self):
        """Move the new file into place and open it to SWMR readers."""
        os.replace(self._pending, self.path)
        self._pending = None
        self.f.swmr_mode = True

    def _copy(self, old: Path, block=4096):
        src, _ = open_read(old)
        try:
            found = Checkpoint.from_rows(src["checkpoint"][()], _slots(src["checkpoint"]))
            ck, self.seq = found
            k = ck.n_samples
            names = [name for name in (*SERIES, *self.fields) if name in src]
            short = [name for name in names if src[name].shape[0] < k]
            if short:
                raise OutputError(f"'{old}' is damaged: dataset '{short[0]}' holds fewer than "
                                  f"the {k} samples its checkpoint vouches for")
            for name in (*SERIES, *self.fields):
                self.ds[name].resize(k, axis=0)
                if name == "p" and name not in src:  # written before normal-stress schedules
                    self.ds[name][:] = self.p0
            last = -math.inf
            for a in range(0, k, block):  # each block checked as read_output checks samples
                rows = {name: src[name][a: min(k, a + block)] for name in names}
                if rows["t"][0] <= last:
                    raise OutputError(f"'{old}' is damaged: its sample times do not increase")
                _check_values(old, rows, self.h)
                last = rows["t"][-1]
                for name, data in rows.items():
                    self.ds[name][a: a + len(data)] = data
            self.count = k
            ck.status = "running"  # killed before its first flush, the resumed run is 'killed'
            self.written, self.t_reached = ck, ck.t
            self.ds["checkpoint"][ck_slot(self.seq)] = ck.row(self.seq)
            self.f.attrs["resumes"] = json.dumps(
                json.loads(src.attrs.get("resumes", "[]") or "[]")
                + [{"t": ck.t, "version": __version__,
                    "changed": _changed_settings(src.attrs["scene"], self.f.attrs["scene"])}])
        finally:
            src.close()

    @property
    def total(self) -> int:
        """Samples stored so far, buffered ones included."""
        return self.count + self._writing + self.nblock + len(self.buf)

    @property
    def _writing(self) -> int:
        return self._job.rows if self._job is not None else 0

    def append(self, t, y, gpl, g, p, profile=True):
        """Buffer the sample (t, y) with its γ̇pl(z) [1/s], schedule value g(t) and normal
        stress p [Pa]; ``profile=False`` stores NaN rows for its χ(z) and γ̇pl(z) (their
        localization diagnostics are still computed)."""
        self.buf.append((t, y.copy(), gpl.copy(), g, p, profile))
        self._after_append()

    def append_rows(self, t, Y, G, g, p, profile):
        """``append`` for k samples at once: arrays of k rows (copied)."""
        self._seal()
        block = tuple(np.array(a) for a in (t, Y, G, g, p, profile))
        self.blocks.append(block)
        self.nblock += len(block[0])
        self._after_append()

    def _after_append(self):
        if self.total - self.count >= self.max_rows:
            self._write_samples()
        elif (self.stream and self.nblock + len(self.buf) >= self.chunk_rows
              and (self._job is None or self._job.done.is_set())):
            self._stream()

    def _stream(self):
        """Write the buffered samples up to the last whole chunk of the profiles in a writer
        thread, while the run steps on.

        HDF5 writes and compresses with the GIL released, and so does the compiled stepper
        (``stepper.advance``), so on a second core the samples go to the file while the next
        steps integrate (whole chunks: each is compressed once). One block is in flight at
        a time and every other access to the file waits for it first (``_settle``), so the
        order on disk stays samples, then checkpoint."""
        self._settle()
        c, start = self.chunk_rows, self.count
        rows = (start + self.nblock + len(self.buf)) // c * c - start
        self._job = _Job(self, self._take(rows), start)
        try:
            self._job.start()
        except RuntimeError:  # no thread to be had: _settle writes the block
            pass

    def _settle(self):
        """Wait for the writer thread's block; raise its error, if any."""
        job = self._job
        if job is None:
            return
        job.wait()
        self._job = None
        if job.error is not None:
            raise job.error
        self._check_freed()
        self.count += job.rows

    def _seal(self):
        """The single rows buffered so far as one block."""
        if self.buf:
            b = self.buf
            self.blocks.append((np.array([r[0] for r in b]), np.array([r[1] for r in b]),
                                np.array([r[2] for r in b]), np.array([r[3] for r in b]),
                                np.array([r[4] for r in b]), np.array([r[5] for r in b])))
            self.nblock += len(b)
            self.buf = []

    def _take(self, rows) -> list:
        """The first ``rows`` buffered samples as blocks, out of the buffer."""
        self._seal()
        first, rest, left = [], [], rows
        for block in self.blocks:
            k = len(block[0])
            if left >= k:
                first.append(block)
            elif left > 0:
                first.append(tuple(a[:left] for a in block))
                rest.append(tuple(a[left:] for a in block))
            else:
                rest.append(block)
            left -= k
        self.blocks = rest
        self.nblock = sum(len(b[0]) for b in rest)
        return first

    def _truncate(self, rows):
        """Keep the first ``rows`` buffered samples."""
        self.blocks = self._take(rows)
        self.nblock = sum(len(b[0]) for b in self.blocks)

    def flush_due(self) -> bool:
        return time.monotonic() - self.last_flush >= self.flush_seconds

    def _write_samples(self):
        """Write every buffered sample here and now (a job that is not started)."""
        self._settle()
        blocks = self._take(self.nblock + len(self.buf))
        if blocks:
            self._job = _Job(self, blocks, self.count)
            self._settle()

    def _write(self, blocks, start):
        """Write ``blocks`` as rows ``start``... of every series and field."""
        t, Y, G, g, p, keep = (np.concatenate(c) for c in zip(*blocks))
        k = len(t)
        lay = self.layout
        if self.moving:
            dz = lay.dz(Y)
            rate, extra = np.einsum("ij,ij->i", G, dz), {"z_edges": lay.nodes(Y)}
        else:
            dz, rate, extra = None if lay.uniform else lay.dz, self.h * lay.mean(G), {}
        cols = {"mu": lay.mu(Y), "slip_rate": rate, "slip": lay.slip(Y), "rho_factor": g,
                "p": p, **diagnostics.localization_series(G, self.h, dz), **extra}
        skip = ~keep.astype(bool)
        chi = lay.chi(Y)
        chi[skip] = G[skip] = np.nan
        cols.update(chi=chi, gamma_pl=G, t=t)
        try:
            for name, data in cols.items():  # "t" last
                ds = self.ds[name]
                ds.resize(start + k, axis=0)
                ds[start:] = data
            for name in cols:
                self.ds[name].flush()
        except (OSError, RuntimeError) as err:
            _failed()
            raise OutputError(f"cannot write '{self.path}': {_reason(err)}; the file keeps "
                              f"every sample up to t = {self.t_reached:.9g} s") from None

    def _check_freed(self):
        if len(H5PY_ERRORS) > self.errors_seen:
            _failed()
            reason = H5PY_ERRORS[-1]
            self.errors_seen = len(H5PY_ERRORS)
            raise OutputError(f"cannot write '{self.path}': {reason}; the file keeps every "
                              f"sample up to t = {self.t_reached:.9g} s")

    def flush(self, checkpoint: Checkpoint | None = None):
        """Write the buffered samples, then (if given) the checkpoint; a checkpoint covers
        only the first ``checkpoint.n_samples`` samples (later ones are dropped)."""
        self.last_flush = time.monotonic()
        self._settle()
        if checkpoint is not None:
            self._truncate(max(0, checkpoint.n_samples - self.count))
        self._write_samples()
        if checkpoint is None:
            return
        self.seq += 1
        try:
            ds = self.ds["checkpoint"]
            ds[ck_slot(self.seq)] = checkpoint.row(self.seq)
            ds.flush()
            self._check_freed()
        except OutputError:
            raise
        except (OSError, RuntimeError) as err:
            _failed()
            raise OutputError(f"cannot write '{self.path}': {_reason(err)}") from None
        self.t_reached = checkpoint.t
        self.written = checkpoint
        if self._pending is not None:
            self.f.flush()
            self._publish()

    def finish(self, checkpoint: Checkpoint, stats: dict, error: str = ""):
        """Final flush, close, then the status, error and solver statistics as attributes.
        A write error before the close (OutputError) leaves the file open for ``abandon``
        to mark it failed; the file's metadata is flushed before it is closed, so that a
        full disk shows there and not in the close, after which HDF5 leaves a file that
        only its own tools reopen. If the attributes cannot be written, the checkpoint
        written first still tells the status."""
        try:
            self.flush(checkpoint)
            self.f.flush()
        except OutputError:
            raise
        except (OSError, RuntimeError) as err:
            _failed()
            raise OutputError(f"cannot write '{self.path}': {_reason(err)}") from None
        except BaseException:
            self.closed = True
            self.f.close()
            raise
        self.closed = True
        try:
            self.f.close()
        except (OSError, RuntimeError) as err:
            _failed()
            raise OutputError(f"cannot close '{self.path}': {_reason(err)}") from None
        # The attributes grow the file. HDF5 marks a file it opens for writing and unmarks
        # it when it closes; a close that fails (a full disk) leaves the mark, and then only
        # HDF5's h5clear opens the file. So they are written only where there is room, and
        # otherwise the closed file's checkpoint tells the status.
        short = _no_room(self.path, FINAL_ROOM)
        if short:
            raise OutputError(f"cannot write the final attributes of '{self.path}': {short}; "
                              f"its samples up to t = {checkpoint.t:.9g} s and its checkpoint "
                              f"('{checkpoint.status}') are written and the file is closed")
        try:
            with h5py.File(self.path, "r+") as f:
                f.attrs.update({f"solver_{k}": v for k, v in stats.items()})
                f.attrs["t_reached"] = checkpoint.t
                f.attrs["error"] = error
                f.attrs["status"] = checkpoint.status
        except (OSError, RuntimeError) as err:
            _failed()
            raise OutputError(f"cannot write the final attributes of '{self.path}': "
                              f"{_reason(err)}; HDF5 may have left it marked open: "
                              f"clear that with 'h5clear -s {self.path}'") from None

    def abandon(self):
        """After a write error: mark the last checkpoint on disk 'failed' (written in place,
        so it needs no new space; a checkpoint whose samples did not all reach the file must
        not vouch for them) and leave the file as it is. HDF5 can crash when it closes a
        file whose writes failed, so the file is not closed here; the command line exits
        without HDF5's clean-up (``cli.console``), and the file's SWMR layout keeps what was
        flushed readable. A closed file (the error came after its close) is left alone:
        its last checkpoint is whole."""
        _failed()
        if self.closed:
            return
        try:
            self._settle()
        except Exception:  # noqa: BLE001  as below
            pass
        if self.written is None:  # the file is still the hidden .NAME.new
            return
        try:
            self.ds["checkpoint"][ck_slot(self.seq + 1)] = replace(
                self.written, status="failed").row(self.seq + 1)
            self.ds["checkpoint"].flush()
        except Exception:  # noqa: BLE001  the file is already in trouble; its last checkpoint stands
            pass


class _Job(threading.Thread):
    """One block of samples written by ``OutputWriter._write`` in a daemon thread, or by
    ``wait`` in the run's thread if the thread has not begun it: a second Ctrl-C can stop
    ``start()`` before or after the thread exists, so whoever takes ``claim`` first writes
    the block, once."""

    def __init__(self, writer, blocks, start):
        super().__init__(name="stzfield-writer", daemon=True)
        self.writer, self.blocks, self.start_row = writer, blocks, start
        self.rows = sum(len(b[0]) for b in blocks)
        self.error = None
        self.claim, self.done = threading.RLock(), threading.Event()

    def run(self):
        if self.claim.acquire(blocking=False):
            self._write()

    def _write(self):
        try:
            self.writer._write(self.blocks, self.start_row)
        except BaseException as err:  # noqa: BLE001  raised in the run's thread by _settle
            self.error = err
        finally:
            self.done.set()

    def wait(self):
        """Until the block is written (here, if the thread has not begun it, or if a
        second Ctrl-C stopped this thread between taking the claim and writing: the same
        rows again at the same place, harmless)."""
        if not self.done.is_set() and self.claim.acquire(blocking=False):
            self._write()
        self.done.wait()


def _slots(ds) -> tuple:
    """The names of a checkpoint dataset's leading entries (its ``slots`` attribute)."""
    names = ds.attrs.get("slots", ",".join(SLOTS))
    return tuple((names.decode() if isinstance(names, bytes) else str(names)).split(","))


def _failed():
    global WRITE_FAILED
    WRITE_FAILED = True
    _silence_h5py()


H5PY_ERRORS: list[str] = []  # errors h5py met while freeing objects (see _silence_h5py)
WRITE_FAILED = False  # set after a write error: HDF5 may then crash when the process exits


def _silence_h5py():
    """Route h5py's object-deallocation errors (a write that fails while an HDF5 object is
    freed: each open object then reports it, through sys.excepthook or
    sys.unraisablehook) into H5PY_ERRORS instead of the terminal; the writer turns them
    into one OutputError. Everything else passes on."""
    import sys
    import traceback

    def from_dealloc(exc, tb):
        return isinstance(exc, (OSError, RuntimeError)) and any(
            "h5py" in f.filename and "dealloc" in f.name for f in traceback.extract_tb(tb))

    if not getattr(sys.unraisablehook, "stzfield", False):
        previous_unraisable = sys.unraisablehook

        def unraisable(u):
            if from_dealloc(u.exc_value, u.exc_traceback) or (
                    "h5py" in repr(u.object) and isinstance(u.exc_value, (OSError, RuntimeError))):
                H5PY_ERRORS.append(_reason(u.exc_value))
            else:
                previous_unraisable(u)

        unraisable.stzfield = True
        sys.unraisablehook = unraisable
    if not getattr(sys.excepthook, "stzfield", False):
        previous_except = sys.excepthook

        def excepthook(kind, exc, tb):
            if from_dealloc(exc, tb):
                H5PY_ERRORS.append(_reason(exc))
            else:
                previous_except(kind, exc, tb)

        excepthook.stzfield = True
        sys.excepthook = excepthook


def check_result_folder(out, names, overwrite=False):
    """OutputError (before any compute) if the results folder ``out`` is an existing file,
    or already holds any of ``names`` and not ``overwrite`` (``lab``, ``stability``)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"output folder '{out}' is an existing file")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"output folder '{out}': '{parent}' is a file, not a folder")
            break
    old = [f for f in names if (out / f).exists()]
    if old and not overwrite:
        raise OutputError(f"'{out}' already holds {', '.join(old)}; pass --force "
                          "(overwrite=True) to replace them")
    folders = [f for f in old if (out / f).is_dir()]
    if folders:
        raise OutputError(f"'{out / folders[0]}' is a folder, not a file it can replace")
    probe_writable(out)


def probe_writable(folder):
    """OutputError unless a file can be created in ``folder`` (tried: the folders the probe
    had to create are removed again)."""
    import os
    import tempfile

    folder = Path(folder)
    missing = []
    p = folder.absolute()
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".stzfield-probe-")
        os.close(fd)
        os.unlink(tmp)
    except OSError as err:
        raise OutputError(f"cannot write into '{folder}': {err.strerror}") from None
    finally:
        for m in missing:
            try:
                m.rmdir()
            except OSError:
                pass


def ck_slot(seq: int) -> int:
    return seq % 2


FINAL_ROOM = 1 << 20  # bytes free that the final attributes need, with a wide margin


def _no_room(path, need) -> str:
    """Why ``need`` more bytes may not fit in the file ``path`` (its disk's free space, the
    process's file-size limit), or ""."""
    import resource

    try:
        st = os.statvfs(path)
        size = os.path.getsize(path)
    except OSError:
        return ""
    if st.f_blocks and st.f_bavail * st.f_frsize < need:  # 0 blocks: sizes not reported
        return f"only {st.f_bavail * st.f_frsize} bytes are free on its disk"
    soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if soft != resource.RLIM_INFINITY and size + need > soft:
        return f"the process's file-size limit ({soft} bytes) is near"
    return ""


def _reason(err: Exception) -> str:
    """The useful part of an HDF5 error message, on one line."""
    import re

    text = str(err)
    found = re.search(r"error message = '([^']*)'", text)
    if found:
        return found.group(1)
    if "(" in text and text.rstrip().endswith(")"):
        text = text.rsplit("(", 1)[1].rstrip().rstrip(")")
    return " ".join(text.split()) or type(err).__name__


# ---------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------


def _attrs(f) -> dict:
    return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}


def _check_ours(path, attrs):
    if "scene" not in attrs or "version" not in attrs:
        raise OutputError(f"'{path}' is an HDF5 file but not a stzfield output file")


def stored_scene(path, text):
    """The scene stored in an output file, validated; OutputError if it is not one."""
    import tomllib

    from .errors import SceneError
    from .scene import make_scene

    try:
        return make_scene(tomllib.loads(text), strict=False)
    except (tomllib.TOMLDecodeError, TypeError, SceneError, RecursionError) as err:
        raise OutputError(f"'{path}' is damaged: its stored scene is not valid "
                          f"({str(err)[:120]})") from None


def _check_layout(path, f, attrs):
    """The datasets a stzfield file has, with consistent shapes; OutputError otherwise."""
    if not isinstance(attrs["scene"], str):
        raise OutputError(f"'{path}' is damaged: its scene attribute is not text")
    for name in (*SERIES, *FIELDS, "z", "rho_profile"):
        if name in ("rho_factor", "p", *diagnostics.NAMES) and name not in f:
            continue  # files of stzfield 0.1 lack some series
        if not isinstance(f.get(name), h5py.Dataset):
            raise OutputError(f"'{path}' is damaged: dataset '{name}' is missing")
    odd = [name for name in (*SERIES, *FIELDS, "z", "dz", "rho_profile", "z_edges")
           if isinstance(f.get(name), h5py.Dataset) and f[name].dtype.kind != "f"]
    if odd:
        raise OutputError(f"'{path}' is damaged: dataset '{odd[0]}' is not numbers "
                          f"({f[odd[0]].dtype})")
    nz = f["z"].shape
    if len(nz) != 1 or f["rho_profile"].shape != nz or ("dz" in f and f["dz"].shape != nz):
        raise OutputError(f"'{path}' is damaged: 'z' is not one value per cell")
    for name in SERIES:
        if name in f and (f[name].ndim != 1 or f[name].maxshape != (None,)):
            raise OutputError(f"'{path}' is damaged: '{name}' is not a time series")
    for name in FIELDS:
        if f[name].ndim != 2 or f[name].shape[1] != nz[0]:
            raise OutputError(f"'{path}' is damaged: '{name}' is not (time, cell)")
    scene = stored_scene(path, attrs["scene"])
    if scene["grid.n"] != nz[0]:
        raise OutputError(f"'{path}' is damaged: its scene has grid.n = {scene['grid.n']}, its "
                          f"data {nz[0]} cells")
    moving = scene["grid.spacing"] == "moving"
    edges = f.get("z_edges")
    if moving != isinstance(edges, h5py.Dataset) or moving and (
            edges.ndim != 2 or edges.shape[1] != nz[0] + 1 or edges.maxshape[0] is not None):
        raise OutputError(f"'{path}' is damaged: 'z_edges' (the cell edges of a moving mesh) "
                          + ("is missing or not (time, edge)" if moving else "is there, but its "
                             "scene has no moving mesh"))


def _check_extent(path, f):
    """OutputError if a chunk of data lies beyond the end of the file (a truncated file
    that only a SWMR reader opens would otherwise read as zeros)."""
    size = os.path.getsize(path)
    for name, ds in f.items():
        if not isinstance(ds, h5py.Dataset):
            continue
        if ds.chunks is None:
            off = ds.id.get_offset()
            end = (off or 0) + ds.id.get_storage_size()
            bad = off is not None and end > size
        else:
            bad = any(c.byte_offset + c.size > size for c in
                      (ds.id.get_chunk_info(i) for i in range(ds.id.get_num_chunks())))
        if bad:
            raise OutputError(f"'{path}' is damaged: its data '{name}' runs past the end of the "
                              "file (truncated?)")


def _state(path, f, attrs) -> tuple[str, Checkpoint | None]:
    """(effective status, best checkpoint) of an open output file."""
    rows = f["checkpoint"][()] if "checkpoint" in f else None
    found = Checkpoint.from_rows(rows, _slots(f["checkpoint"])) if rows is not None else None
    ck = found[0] if found else None
    status = attrs.get("status", "running")
    if found and status != "running" and np.any(rows[:, 0] > found[1]):
        # a later slot that fails its checksum: the file vouches for the older one only
        attrs["error"] = (f"its newest checkpoint is damaged; the file vouches for the samples "
                          f"up to t = {ck.t:.9g} s of the older one, where a resume continues "
                          f"(the run had said: {attrs.get('error') or status})")
    if status == "running" and ck is not None and ck.status != "running":
        status = ck.status  # the final attributes could not be written (a write error)
        attrs.setdefault("error", "")
        if not attrs["error"] and ck.status == "complete":
            attrs["error"] = ("the run is complete, but its final attributes could not be "
                              "written (see its log); every sample is stored, and the "
                              "solver statistics are those of its checkpoint")
        elif not attrs["error"] and ck.status == "interrupted":
            attrs["error"] = (f"the run was interrupted, and its final attributes could not "
                              f"be written (see its log); every sample up to t = {ck.t:.9g} s "
                              f"is stored; continue with: stzfield run --resume {path}")
        elif not attrs["error"]:
            attrs["error"] = (f"the run stopped on an error while writing this file (see its "
                              f"log); every sample up to t = {ck.t:.9g} s is stored; continue "
                              f"with: stzfield run --resume {path}")
    if status == "running" and not is_locked(path):
        status = "killed"
    return status, ck


def file_info(path) -> dict:
    """Status and progress of an output file without reading its arrays: status,
    t_reached [s], n_samples, error, scene (TOML), scene_name, format, checkpoint."""
    path = check_hdf5(path)
    f, swmr = open_read(path)
    try:
        attrs = _attrs(f)
        _check_ours(path, attrs)
        _check_layout(path, f, attrs)
        status, ck = _state(path, f, attrs)
        if swmr and status != "running":
            _check_extent(path, f)
        n = f["t"].shape[0] if status == "complete" or ck is None else min(ck.n_samples, f["t"].shape[0])
        short = [name for name, ds in f.items() if isinstance(ds, h5py.Dataset) and ds.ndim
                 and ds.maxshape[0] is None and ds.shape[0] < n]
        if short:
            raise OutputError(f"'{path}' is damaged: dataset '{short[0]}' holds "
                              f"{f[short[0]].shape[0]} samples, the file {n}")
        return {"status": status, "t_reached": ck.t if ck else float(attrs.get("t_reached", math.nan)),
                "n_samples": n, "scene": attrs["scene"],
                "error": str(attrs.get("error", "")) or (KILLED.format(t=ck.t, path=path)
                                                        if status == "killed" and ck else ""),
                "scene_name": attrs.get("scene_name", ""), "format": int(attrs.get("stzfield_format", 1)),
                "checkpoint": ck, "attrs": attrs, "needs_repair": swmr and status != "running"}
    except (OSError, RuntimeError, KeyError, ValueError, TypeError) as err:
        if isinstance(err, OutputError):
            raise
        raise OutputError(f"'{path}' is damaged ({_reason(err)})") from None
    finally:
        f.close()


KILLED = ("the writer stopped without closing the file (killed, crashed or out of memory); "
          "every sample up to t = {t:.9g} s is stored; continue with: stzfield run --resume {path}")


def repair(path) -> bool:
    """Rewrite a file that only a SWMR reader can open (its writer was killed, or stopped
    on a write error) as a plain HDF5 file with its effective status and error and the
    samples its checkpoint vouches for; False if it needs no repair, its writer is alive,
    or it cannot be rewritten (a full disk, a read-only folder)."""
    path = check_hdf5(path)
    info = file_info(path)
    if not info["needs_repair"]:
        return False
    try:
        lock = WriterLock(path).acquire()
    except OutputError:
        return False
    tmp = path.with_name(path.name + ".repair")
    try:
        src, _ = open_read(path)
        with src, h5py.File(tmp, "w", libver="latest") as dst:
            k = info["n_samples"]
            for name, ds in src.items():
                if ds.ndim and ds.maxshape[0] is None:
                    dst.create_dataset(name, data=ds[:k], maxshape=ds.maxshape, chunks=ds.chunks,
                                       compression=ds.compression,
                                       compression_opts=ds.compression_opts, shuffle=ds.shuffle)
                else:
                    dst.create_dataset(name, data=ds[()])
                dst[name].attrs.update({a: v for a, v in ds.attrs.items()
                                        if a not in ("DIMENSION_LIST", "REFERENCE_LIST",
                                                     "CLASS", "NAME")})
            if "slot" in dst:
                _dimensions(dst)
            dst.attrs.update(src.attrs)
            ck = info["checkpoint"]
            t = ck.t if ck else 0.0
            error = info["error"] or KILLED.format(t=t, path=path)
            dst.attrs.update(status=info["status"], t_reached=t, error=error)
        os.replace(tmp, path)
        return True
    except OSError:
        tmp.unlink(missing_ok=True)
        return False
    finally:
        lock.release()


def read_output(path, repair_killed: bool = True, as_xarray: bool = False):
    """All datasets and attributes of an output file as numpy arrays and strings.

    ``attrs['status']`` is the effective status (see the module docstring); the arrays
    hold the samples the checkpoint vouches for. A killed file is repaired first (unless
    ``repair_killed=False`` or it cannot be written). Raises OutputError, with one line
    naming the file and the problem, for missing, empty, foreign or damaged files.
    ``as_xarray=True`` returns an ``xarray.Dataset`` with coordinates t [s] and z [m], units
    and long names (also for a running file; needs the optional xarray package).
    """
    path = check_hdf5(path)
    info = file_info(path)
    if info["needs_repair"] and repair_killed:
        repair(path)
        info = file_info(path)
    f, _ = open_read(path)
    try:
        n = info["n_samples"]
        out = {k: (ds[:n] if ds.ndim and ds.maxshape[0] is None else ds[()])
               for k, ds in f.items() if k not in ("checkpoint", "slot", "entry", "node")
               and isinstance(ds, h5py.Dataset)}
    except (OSError, RuntimeError, KeyError, ValueError, TypeError) as err:
        raise OutputError(f"'{path}' is damaged ({_reason(err)})") from None
    finally:
        f.close()
    _check_values(path, out, stored_scene(path, info["scene"])["loading.h"]
                  if "z_edges" in out else None)
    attrs = dict(info["attrs"])
    attrs["status"] = info["status"]
    attrs.setdefault("t_reached", info["t_reached"])
    if info["checkpoint"] is not None:  # a file whose final attributes were not written
        for k, v in info["checkpoint"].stats.items():
            attrs.setdefault(f"solver_{k}", v)
    if info["status"] == "killed" and not attrs.get("error"):
        attrs["error"] = KILLED.format(t=info["t_reached"], path=path)
    out["attrs"] = attrs
    return to_xarray(out) if as_xarray else out


def to_xarray(d):
    """An ``xarray.Dataset`` of the dict of ``read_output``."""
    import xarray as xr

    data = {}
    for name, values in d.items():
        if name in ("attrs", "t", "z"):
            continue
        dims = (("t", "node") if name == "z_edges" else ("t", "z") if np.ndim(values) == 2
                else ("z",) if name in PROFILES else ("t",))
        data[name] = (dims, values, {"units": UNITS.get(name, "1"),
                                     "long_name": LONG_NAMES.get(name, name)})
    coords = {c: (c, d[c], {"units": UNITS[c], "long_name": LONG_NAMES[c]}) for c in ("t", "z")}
    return xr.Dataset(data, coords=coords, attrs={k: v if isinstance(v, (str, int, float))
                                                  else str(v) for k, v in d["attrs"].items()})


def cell_edges(d, rows=None) -> np.ndarray:
    """The cell edges [m] of the samples ``rows`` of an output dict (``read_output``),
    samples × N + 1: each sample's own on a moving mesh (``z_edges``), else the fixed ones."""
    t = d["t"] if rows is None else d["t"][rows]
    if "z_edges" in d:
        return d["z_edges"] if rows is None else d["z_edges"][rows]
    fixed = np.r_[0.0, np.cumsum(d["dz"])] if "dz" in d else np.r_[
        0.0, 0.5 * (d["z"][1:] + d["z"][:-1]), 2 * d["z"][-1] - d["z"][-2]]  # files before 0.3
    return np.broadcast_to(fixed, (t.size, fixed.size))


def profile_rows(d) -> np.ndarray:
    """Which samples of an output dict (``read_output``) hold profiles χ(z), γ̇pl(z): all
    unless the scene set output.profile_dt, which leaves the others' rows NaN."""
    return ~np.isnan(d["chi"][:, 0])


def _check_values(path, d, h=None):
    """OutputError unless the samples are what a run writes: t increasing, finite μ and
    slip, rows of χ either finite > 0 with finite γ̇pl or (no profile kept) both all NaN,
    cell edges of a moving mesh in order from 0 to h [m], the layer's thickness (random
    damage to raw data is otherwise not detected)."""
    t, chi, g = d["t"], d["chi"], d["gamma_pl"]
    kept = profile_rows(d)
    with np.errstate(invalid="ignore"):
        ok = (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0) and np.all(np.isfinite(d["mu"]))
              and np.all(np.isfinite(d["slip"])) and np.all(np.isfinite(chi[kept]))
              and np.all(chi[kept] > 0) and np.all(np.isnan(chi[~kept]))
              and np.all(np.isfinite(g[kept])) and np.all(np.isnan(g[~kept])))
    if "z_edges" in d:
        edges = d["z_edges"]
        ok = ok and bool(np.all(np.isfinite(edges)) and np.all(np.diff(edges, axis=1) > 0)
                         and np.all(edges[:, 0] == 0.0)
                         and np.all(np.abs(edges[:, -1] - h) <= 1e-12 * h))
    if not ok:
        raise OutputError(f"'{path}' is damaged: its samples are not valid (times not "
                          "increasing, or a non-finite value, or χ <= 0, or cell edges out of "
                          "order)")


def _speed_over_p(load, p0, T) -> float:
    """∫ |v(t)|/p(t) dt over [0, T] [m/Pa]: exact for constant forcing; else 64 midpoints in
    each segment between the forcing's switches (an oscillation counted at its amplitude)."""
    if load.schedule == "constant" and not len(load.pp):
        return load.max_speed() / p0 * T
    edges = [0.0, *load.breaks(0.0, T), T]
    total = 0.0
    for a, b in zip(edges, edges[1:]):
        t_ref, v0, v1 = load.segment(a)
        for k in range(64):
            t = a + (b - a) * (k + 0.5) / 64
            total += (abs(v0 + v1 * (t - t_ref)) + load.amplitude) / load.p(t) * (b - a) / 64
    return total


def estimate_size(scene) -> tuple[int, float]:
    """(samples, bytes) a run of ``scene`` is expected to write: the regular grid plus the
    samples at slip events, bounded by the total variation of μ (about twice the loading,
    2 k ∫|v|/p dt with k at most G/h) over output.dmu, doubled for the slip-rate samples;
    profiles only on T/output.profile_dt of them if it is set. Uncompressed bytes; an
    estimate, not a bound, for machines stiffer than G/h."""
    T, n = scene["loading.duration"], scene["grid.n"]
    dt = scene["output.dt"] or T / 1000
    regular = T / dt + 1
    from .loading import Loading

    load = Loading(scene)
    # a machine stiffer than the layer (G/h) is used to make it slide steadily: the layer's
    # own G/h bounds the stress variation of its events
    k = min(load.stiffness, scene["material.G"] / scene["loading.h"])
    loading = 2 * k * _speed_over_p(load, scene["loading.p"], T)
    events = 2 * loading / scene["output.dmu"]
    rows = regular + events
    pdt = scene["output.profile_dt"]
    profiles = min(rows, T / max(pdt, dt) + 1) if pdt > 0 else rows
    edges = rows * 8.0 * (n + 1) if scene["grid.spacing"] == "moving" else 0.0
    return int(min(rows, 1e18)), rows * 8.0 * len(SERIES) + profiles * 8.0 * 2 * n + edges


def _number(x):
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def describe(path) -> str:
    """One line about an output file (repaired first if killed): status, progress,
    samples, solver statistics."""
    info = file_info(path)
    if info["needs_repair"] and repair(path):
        info = file_info(path)
    a = info["attrs"]
    scene = stored_scene(path, info["scene"])
    T = scene["loading.duration"]
    ck = info["checkpoint"]
    stats = ck.stats if ck else {k: _number(a.get(f"solver_{k}", 0)) for k in STATS}
    line = (f"{path}: {info['status']}, t = {info['t_reached']:.6g} of {T:.6g} s, "
            f"{info['n_samples']} samples, scene {info['scene_name']!r}, "
            f"{a.get('solver_method', scene['solver.method'])}, {stats.get('steps', 0):.0f} steps "
            f"({stats.get('rejected', 0):.0f} rejected), {_number(stats.get('wall_time', 0)):.3g} s, "
            f"stzfield {a.get('version', '?')}")
    if info["status"] != "complete" and (info["error"] or info["status"] == "killed"):
        line += f"; {info['error'] or KILLED.format(t=info['t_reached'], path=path)}"
    if a.get("error_estimate"):
        from .accuracy import worst

        try:
            w = worst(json.loads(a["error_estimate"]))
        except (ValueError, KeyError, TypeError):
            w = None
        if w:
            line += f"; estimated error of event measures <= {w['relative']:.2g} (relative, {w['quantity']})"
    state = a.get("accuracy_state", "")
    if state in ("unmet", "interrupted"):
        target = stored_scene(path, info["scene"])["accuracy.target"]
        line += (f"; accuracy.target = {target:g} NOT met" + (
            f" (its refinement was interrupted; continue with: stzfield estimate {path})"
            if state == "interrupted" else ""))
    return line
