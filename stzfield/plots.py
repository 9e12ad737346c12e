"""Plots of output files: stress, slip rate, kymographs of χ and γ̇pl, localization."""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib import ticker  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402
import numpy as np  # noqa: E402

from ._version import __version__  # noqa: E402
from .errors import OutputError  # noqa: E402
from .files import replace_file  # noqa: E402
from .output import cell_edges, profile_rows, read_output, stored_scene  # noqa: E402

KINDS = ("stress", "rho", "slip_rate", "chi", "gamma_pl", "localization", "profiles")
LAYER_ONLY = ("rho", "gamma_pl", "localization", "profiles")  # none for a single cell
MARK = b"Software\x00stzfield"  # the PNG text chunk every plot of this module carries
LEGACY = b"Software\x00Matplotlib"  # plots of stzfield before the mark


def plot_paths(path, cells=2) -> list[Path]:
    """Every PNG ``plot_run`` may write for a run of ``cells`` cells in ``path``
    (<stem>_<kind>.png)."""
    path = Path(path)
    return [path.with_name(f"{path.stem}_{kind}.png") for kind in KINDS
            if cells > 1 or kind not in LAYER_ONLY]


def check_plot_targets(paths, overwrite=False, hint="pass --force to replace it"):
    """OutputError unless each existing file among ``paths`` is a plot (a PNG that
    stzfield wrote, or matplotlib: plots of stzfield before its mark), or ``overwrite``;
    re-plotting a run replaces its plots. A symbolic link is someone else's: with
    ``overwrite`` the link itself is replaced, never what it points to; a folder never."""
    for p in map(Path, paths):
        if p.is_dir() and not p.is_symlink():
            raise OutputError(f"'{p}' is a folder; a plot goes there")
        if overwrite or not os.path.lexists(p):
            continue
        if p.is_symlink():
            raise OutputError(f"'{p}' is a symbolic link; {hint} (the link, not what it "
                              "points to)")
        if not _plot(p):
            raise OutputError(f"'{p}' exists and is not a plot (a PNG of stzfield or "
                              f"matplotlib); {hint}")


def _plot(path) -> bool:
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
    except OSError:
        return False
    return head.startswith(b"\x89PNG") and (MARK in head or LEGACY in head)


class _PlainLogFormatter(ticker.LogFormatterSciNotation):
    """matplotlib's labels of log axes (10⁻³, 2×10⁻³) as plain text, not mathtext, whose
    parser (pyparsing) made a whole ``stzfield plot`` of the default scene's file take
    2.25 s instead of 1.77 s (medians of 7 processes in turns). Same labels, same places."""

    _SUP = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")

    def __call__(self, x, pos=None):
        text = super().__call__(x, pos)
        inner = re.fullmatch(r"\$\\mathdefault\{(.*)\}\$", text)
        if inner is None:
            return text
        return re.sub(r"\^\{(-?\d+)\}", lambda m: m.group(1).translate(self._SUP),
                      inner.group(1).replace("\\times", "×")).replace("-", "−")


def _plain_log_labels(fig):
    for ax in fig.axes:  # colour bars included
        for axis in (ax.xaxis, ax.yaxis):
            for f in (axis.get_major_formatter(), axis.get_minor_formatter()):
                if type(f) is ticker.LogFormatterSciNotation:
                    f.__class__ = _PlainLogFormatter  # keeps the formatter's own settings


def savefig(fig, out, dpi) -> Path:
    """Write ``fig`` as a PNG marked as stzfield's, whole or not at all
    (``files.replace_file``: a link at ``out`` is replaced, not followed)."""
    _plain_log_labels(fig)
    fig.tight_layout()
    try:
        return replace_file(out, lambda tmp: fig.savefig(
            tmp, dpi=dpi, format="png", metadata={"Software": f"stzfield {__version__}"}),
            suffix=".png")
    finally:
        plt.close(fig)


def plot_run(path, log_time=False, profile_times=None, overwrite=False) -> list[Path]:
    """Write the PNGs of one run next to its file and return their paths.

    Always: <stem>_stress.png, <stem>_slip_rate.png, <stem>_chi.png (kymograph of χ(z, t);
    it and the γ̇pl kymograph need two stored profiles on the time axis, see
    output.profile_dt). For N > 1 also: <stem>_gamma_pl.png (kymograph of γ̇pl, log colour scale),
    <stem>_localization.png (localization index and band width over time) and
    <stem>_profiles.png (χ(z) and γ̇pl(z) at ``profile_times`` [s]; default: the time of
    peak slip rate and three others). ``log_time`` draws time on a log axis. A file of such
    a name that is not a plot is refused (OutputError, ``check_plot_targets``) unless
    ``overwrite``.
    """
    path = Path(path)
    d = read_plottable(path)
    check_plot_targets(plot_paths(path, d["z"].size), overwrite)
    title = f"{d['attrs'].get('scene_name', path.stem)} ({d['attrs']['status']})"
    p = _scene_value(d, "p")
    keep = d["t"] > 0 if log_time else np.ones(d["t"].size, bool)
    t = d["t"][keep] * 1e3
    written = []

    def time_axis(ax):
        ax.set_xlabel("time [ms]")
        if log_time:
            ax.set_xscale("log")

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, d["mu"][keep] * p / 1e6, lw=1)
    ax.set(ylabel="shear stress μp [MPa]", title=title)
    _shade_vibration(ax, d, keep)
    time_axis(ax)
    written.append(_save(fig, path, "stress"))
    if np.any(d["rho_profile"] > 0) and d["z"].size > 1:  # one cell: a single dot, no plot
        fig, ax = plt.subplots(figsize=(4, 4))
        rho = d["rho_profile"]
        ax.semilogx(np.maximum(rho, rho[rho > 0].min() * 1e-3), d["z"] * 1e3, "o-", ms=2, lw=1)
        ax.set(xlabel="ρ_w f(z)  (ρ(z, t) = ρ_w f(z) g(t))", ylabel="z [mm]",
               title="vibration intensity")
        written.append(_save(fig, path, "rho"))

    fig, ax = plt.subplots(figsize=(9.5, 3.5))
    rate = np.abs(d["slip_rate"][keep])
    positive = rate[rate > 0]
    from .loading import Loading

    load = Loading(d["scene"])
    v_t = np.abs([load.v(ti) for ti in d["t"][keep]])
    floor = positive.min() / 10 if positive.size else max(v_t.max(), 1e-30) * 1e-6
    ax.semilogy(t, np.maximum(rate, floor), lw=1, label="h⟨γ̇pl⟩")
    ax.semilogy(t, np.maximum(v_t, floor), color="k", ls=":", lw=1,
                label="load-point velocity v(t)")
    _shade(ax, t, rate == 0, "jammed: slip rate exactly 0 (drawn at the floor)")
    ax.set_ylim(bottom=floor / 2)
    ax.set(ylabel="slip rate [m/s]", title=title)
    time_axis(ax)
    _legend(fig, ax)
    written.append(_save(fig, path, "slip_rate"))

    z_mm = d["z"] * 1e3
    kept = profile_rows(d)  # output.profile_dt may leave rows NaN
    rows = keep & kept
    wide = rows.sum() >= 2  # a kymograph needs two profiles on its time axis (a log axis drops t = 0)
    tp, chi = d["t"][rows] * 1e3, d["chi"][rows]
    at = _cell_grid(d, rows) if wide else None
    if wide:
        fig, ax = plt.subplots(figsize=(7, 3.5))
        if z_mm.size == 1:
            ax.plot(tp, chi[:, 0], lw=1)
            ax.set(ylabel="χ (uniform layer)", title=title)
        else:
            mesh = ax.pcolormesh(*at, chi, shading="flat", cmap="viridis",
                                 norm=LogNorm() if chi.max() > 10 * chi.min() else None)
            fig.colorbar(mesh, ax=ax, label="compactivity χ")
            ax.set(ylabel="z [mm]", title=title)
        time_axis(ax)
        written.append(_save(fig, path, "chi"))
    if z_mm.size == 1:
        return written

    g_all = np.abs(d["gamma_pl"][kept])
    top = g_all.max() if g_all.max() > 0 else 1.0
    if wide:
        g = np.abs(d["gamma_pl"][rows])
        fig, ax = plt.subplots(figsize=(7, 3.5))
        mesh = ax.pcolormesh(*at, np.maximum(g, top * 1e-8), shading="flat",
                             cmap="magma", norm=LogNorm(vmin=top * 1e-8, vmax=top))
        fig.colorbar(mesh, ax=ax, label="|γ̇pl| [1/s] (floor 1e-8 × max)")
        ax.set(ylabel="z [mm]", title=title)
        time_axis(ax)
        written.append(_save(fig, path, "gamma_pl"))

    fig, ax = plt.subplots(figsize=(9.5, 3.5))
    ax.plot(t, d["localization_index"][keep], lw=1, label="localization index")
    h = d["dz"].sum() if "dz" in d else z_mm.size * (d["z"][1] - d["z"][0])  # files before 0.3
    ax.plot(t, d["band_width"][keep] / h, lw=1,
            label="band width / h")
    _shade(ax, t, ~np.isfinite(d["localization_index"][keep]),
           "jammed: no plastic flow (no band to measure)")
    ax.set(ylabel="fraction of the thickness", ylim=(0, 1.05), title=title)
    time_axis(ax)
    _legend(fig, ax)
    written.append(_save(fig, path, "localization"))

    asked = profile_times is not None
    if not asked:
        j = int(np.argmax(np.abs(d["slip_rate"])))
        profile_times = sorted({d["t"][j], *np.quantile(d["t"], [0.25, 0.75, 1.0])})
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), sharey=True)
    g_floor = 1e-8 * top
    at = np.flatnonzero(kept)
    nearest = {when: int(at[np.argmin(np.abs(d["t"][at] - when))]) for when in profile_times}
    gap = max(np.median(np.diff(d["t"])) if d["t"].size > 1 else 0.0, 1e-12)
    for when, i in nearest.items():
        if asked and abs(d["t"][i] - when) > gap:
            print(f"stzfield: {path}: no profile stored at t = {when * 1e3:.6g} ms; drawn the "
                  f"nearest, t = {d['t'][i] * 1e3:.6g} ms (output.profile_dt = "
                  f"{d['scene']['output.profile_dt']:g} s)", file=sys.stderr)
    for i in sorted(set(nearest.values())):
        g = np.abs(d["gamma_pl"][i])
        label = f"t = {d['t'][i] * 1e3:.4g} ms" + (" (jammed: γ̇pl = 0, at the floor)"
                                                    if not np.any(g > 0) else "")
        e = cell_edges(d, [i])[0]
        zi = 0.5e3 * (e[1:] + e[:-1])
        axes[0].plot(d["chi"][i], zi, lw=1, label=label)
        axes[1].semilogx(np.maximum(g, g_floor), zi, lw=1)
    axes[0].set(xlabel="χ", ylabel="z [mm]", title=title)
    axes[1].set(xlabel="|γ̇pl| [1/s] (floor 1e-8 × max)")
    axes[1].set_xlim(left=g_floor / 2)
    _legend(fig, axes[1])
    handles, labels = axes[0].get_legend_handles_labels()
    axes[1].legend(handles, labels, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8,
                   frameon=False)
    written.append(_save(fig, path, "profiles"))
    return written


def _cell_grid(d, rows):
    """(t [ms], z [mm]) corners of the cells of the samples ``rows`` for a flat-shaded
    pcolormesh, (samples + 1) × (N + 1) each: times halfway between samples, the cells'
    edges (on a moving mesh, halfway between two samples' edges)."""
    t, e = d["t"][rows], cell_edges(d, rows)
    te = np.r_[t[0], 0.5 * (t[1:] + t[:-1]), t[-1]]
    ze = np.vstack([e[:1], 0.5 * (e[1:] + e[:-1]), e[-1:]])
    return np.broadcast_to(1e3 * te[:, None], ze.shape), 1e3 * ze


def _shade(ax, t, mask, label):
    """Shade the time intervals where ``mask`` holds (one legend entry)."""
    if not np.any(mask):
        return
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    for k, (a, b) in enumerate(zip(edges[0::2], edges[1::2] - 1)):
        ax.axvspan(t[a], t[min(b + 1, t.size - 1)], color="tab:blue", alpha=0.12, lw=0,
                   label=label if k == 0 else None)


def _legend(fig, ax):
    """The legend beside the axes, off the data."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)


def _shade_vibration(ax, d, keep):
    """Grey bands where the vibration schedule g(t) is on (as in the paper's Fig. 3)."""
    g = d["rho_factor"][keep]
    if not np.any(d["rho_profile"] > 0) or np.all(g == g[0]):
        return
    t = d["t"][keep] * 1e3
    on = g > 0
    edges = np.flatnonzero(np.diff(on.astype(int)))
    starts = [0] if on[0] else []
    starts += [e + 1 for e in edges if not on[e]]
    ends = [e + 1 for e in edges if on[e]] + ([len(t) - 1] if on[-1] else [])
    for a, b in zip(starts, ends):
        ax.axvspan(t[a], t[b], color="0.85", zorder=0, lw=0)


def _scene_value(d, key):
    return d["scene"][f"loading.{key}"]


def read_plottable(path):
    """read_output plus the stored scene; OutputError for a file with fewer than two
    samples (nothing to draw yet)."""
    d = read_output(path)
    if d["t"].size < 2:
        raise OutputError(f"'{path}' holds {d['t'].size} sample(s): nothing to plot yet")
    d["scene"] = stored_scene(path, d["attrs"]["scene"])
    return d


def _save(fig, path, what):
    return savefig(fig, path.with_name(f"{path.stem}_{what}.png"), dpi=120)


def case_labels(scenes) -> list[str]:
    """'key = value unit' labels from the keys in which the scenes differ (e.g.
    'p = 50 MPa, ρ = 0.001'), or the scene names if they do not differ."""
    from .scene import SCHEMA

    keys = [k for k in SCHEMA if len({repr(s[k]) for s in scenes}) > 1 and k != "output.path"]
    names = {"loading.p": ("p", 1e6, "MPa"), "effects.vibration.rho": ("ρ", 1, ""),
             "loading.v": ("v", 1, "m/s"), "loading.duration": ("duration", 1e-3, "ms"),
             "grid.n": ("N", 1, "")}
    labels = []
    for s in scenes:
        parts = []
        for k in keys:
            name, scale, unit = names.get(k, (k.rsplit(".", 1)[-1], 1, SCHEMA[k].unit))
            value = s[k] / scale if isinstance(s[k], (int, float)) and not isinstance(s[k], bool) \
                else s[k]
            unit = "" if unit in ("-", "") else f" {unit}"
            parts.append(f"{name} = {value:g}{unit}" if isinstance(value, float) else
                         f"{name} = {value}{unit}")
        labels.append(", ".join(parts) or s.name)
    return labels


def plot_compare(paths, out, overwrite=False) -> Path:
    """Stress, slip rate and slip of several runs overlaid in one PNG (paper Fig. 4 style),
    each labelled by the scene keys in which the runs differ; the legend beside the axes.
    An ``out`` that is not a plot is refused unless ``overwrite``."""
    data = [read_plottable(path) for path in paths]
    check_plot_targets([out], overwrite)
    fig, axes = plt.subplots(3, 1, figsize=(8.5, 8), sharex=True)
    for d, label in zip(data, case_labels([d["scene"] for d in data])):
        t_ms = d["t"] * 1e3
        axes[0].plot(t_ms, d["mu"] * _scene_value(d, "p") / 1e6, lw=1, label=label)
        _shade_vibration(axes[0], d, np.ones(t_ms.size, bool))
        floor = 1e-3 * abs(_scene_value(d, "v"))
        axes[1].semilogy(t_ms, np.maximum(np.abs(d["slip_rate"]), floor), lw=1)
        axes[2].plot(t_ms, d["slip"] * 1e3, lw=1)
    axes[1].axhline(abs(_scene_value(d, "v")), color="k", ls=":", lw=1)
    axes[1].set_ylim(floor / 2, None)
    if any(np.any(dd["slip_rate"] == 0) for dd in data):
        axes[1].text(0.01, 0.03, "slip rate 0 (jammed) drawn at 1e-3 v", fontsize=7,
                     transform=axes[1].transAxes, color="0.3")
    axes[0].set(ylabel="shear stress [MPa]")
    axes[1].set(ylabel="slip rate h⟨γ̇pl⟩ [m/s]")
    axes[2].set(ylabel="slip [mm]", xlabel="time [ms]")
    _legend(fig, axes[0])
    return savefig(fig, out, dpi=110)


STABILITY_COLOURS = {"stable": "#d9ecd0", "stick-slip": "#f4c7a1", "saddle": "#e8a3a3",
                     "banding": "#b9cbe8", "none": "#dddddd"}
SIM_MARKERS = {"steady": ("o", "#2a7a2a"), "stick-slip": ("x", "#b34700"),
               "slow slip": ("^", "#8a5a00"), "banded": ("s", "#1f4e9a")}


def plot_stability(smap, check, out) -> Path:
    """The linear classes of a stability map (``stability.StabilityMap``) as coloured
    cells on log axes, the critical stiffness k_c(v) on a stiffness map, and, with a
    ``check``, each run's class as a marker (open: marginal)."""
    from matplotlib.patches import Patch

    kinds = list(STABILITY_COLOURS)
    code = np.vectorize(lambda k: kinds.index(k))(smap.kind)
    fig, ax = plt.subplots(figsize=(7.5, 4.8))

    def edges(x):
        lx = np.log(x)
        mid = 0.5 * (lx[1:] + lx[:-1]) if x.size > 1 else np.array([])
        step = (lx[1] - lx[0]) if x.size > 1 else 0.1
        return np.exp(np.r_[lx[0] - step / 2, mid, lx[-1] + step / 2])

    from matplotlib.colors import ListedColormap

    ax.pcolormesh(edges(smap.v), edges(smap.y), code, cmap=ListedColormap(list(STABILITY_COLOURS.values())),
                  vmin=-0.5, vmax=len(kinds) - 0.5, shading="flat")
    ax.set_xscale("log")
    ax.set_yscale("log")
    handles = [Patch(color=STABILITY_COLOURS[k], label=f"linear: {k}") for k in kinds
               if np.any(smap.kind == k)]
    if smap.axis == "stiffness":
        v, kc = smap.kc_curve
        ok = (kc > 0) & np.isfinite(kc)
        if np.any(ok):
            handles += ax.plot(np.where(ok, v, np.nan), kc, "k-", lw=1.5,
                               label="k_c(v), linear theory")
        G_h = smap.scene["material.G"] / smap.scene["loading.h"]
        handles.append(ax.axhline(G_h, color="0.3", ls="--", lw=1, label="k = G/h (the paper)"))
        ax.set_ylim(edges(smap.y)[0], edges(smap.y)[-1])
    if check is not None:
        ykey = f"loading.{smap.axis}"
        for kind, (m, c) in SIM_MARKERS.items():
            for marginal in (False, True):
                rows = [r for r in check.rows if r["sim_kind"] == kind and r["marginal"] == marginal]
                if rows:
                    style = ({"c": c} if m == "x" else
                             {"facecolors": "none" if marginal else c, "edgecolors": c})
                    h = ax.scatter([r["loading.v"] for r in rows], [r[ykey] for r in rows],
                                   marker=m, s=28, linewidths=1.2, **style,
                                   label=f"simulated: {kind}" if not marginal else None)
                    if not marginal:
                        handles.append(h)
    ax.set_xlabel("load-point velocity v [m/s]")
    ax.set_ylabel("loading stiffness k [Pa/m]" if smap.axis == "stiffness" else "normal stress p [Pa]")
    sc = smap.scene
    ax.set_title(f"{sc.name}: N = {sc['grid.n']}, ρ = {smap.rho:g}", fontsize=10)
    ax.legend(handles=handles, fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    return savefig(fig, out, dpi=110)


def plot_lab(kind, res, scene, out) -> Path:
    """The plot of one lab protocol (``lab.write_lab``): μ_ss(v), χ_ss(v) for ``steady``;
    μ against slip around the step for ``step``; μ(t) and Δμ_peak against hold time for
    ``shs``."""
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    if kind == "steady":
        br = res["branches"]
        if br.size:
            axes[0].semilogx(br[:, 0], br[:, 2], ".", ms=3, color="0.6", label="every branch")
            axes[1].semilogx(br[:, 0], br[:, 1], ".", ms=3, color="0.6")
        axes[0].semilogx(res["v"], res["mu"], "-", label="most stable branch")
        axes[1].semilogx(res["v"], res["chi"], "-")
        axes[0].set(xlabel="v [m/s]", ylabel="steady friction μ_ss")
        axes[1].set(xlabel="v [m/s]", ylabel="steady compactivity χ_ss")
        axes[0].legend(fontsize=7)
    elif kind == "step":
        d = res["data"]
        after = d["t"] >= res["t_step"]
        s0 = d["slip"][after][0]
        axes[0].plot(d["t"] * 1e3, d["mu"], lw=1)
        axes[0].axvline(res["t_step"] * 1e3, color="0.5", ls=":")
        axes[0].set(xlabel="time [ms]", ylabel="μ")
        axes[1].plot((d["slip"][after] - s0) * 1e6, d["mu"][after], lw=1)
        for y, lab in ((res["mu_ss0"], "μ_ss0"), (res["mu_ss1"], "μ_ss1")):
            axes[1].axhline(y, color="0.5", ls="--", lw=0.8)
            axes[1].text(0, y, lab, fontsize=7, va="bottom")
        axes[1].set(xlabel="slip after the step [µm]", ylabel="μ",
                    title=f"v {res['v0']:g} → {res['v1']:g} m/s: a = {res['direct_effect']:.3g}, "
                    f"a - b = {res['a_minus_b']:.3g}", )
        axes[1].title.set_fontsize(8)
    else:
        d = res["data"]
        axes[0].plot(d["t"] * 1e3, d["mu"], lw=1)
        axes[0].set(xlabel="time [ms]", ylabel="μ")
        rows = res["rows"]
        axes[1].semilogx([r["hold"] for r in rows], [r["delta_mu_peak"] for r in rows], "o-",
                         label="Δμ peak on re-shear")
        axes[1].semilogx([r["hold"] for r in rows], [r["relaxation"] for r in rows], "s--",
                         label="relaxation during the hold")
        axes[1].set(xlabel="hold time [s]", ylabel="Δμ")
        axes[1].legend(fontsize=7)
    fig.suptitle(f"{scene.name}", fontsize=9)
    return savefig(fig, out, dpi=110)


def plot_fit(res, out) -> Path:
    """A fit (``fit.write_fit``): record and fitted μ(t), residuals, the correlation matrix
    of the fitted coordinates and the misfit profiles Δχ² of each free key."""
    p = res.problem
    rec = p.record
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    ax = axes[0, 0]
    t = p.times
    if rec.events is None:
        ax.plot(rec.t * 1e3, rec.mu, ".", ms=2, color="0.5", label="record")
    else:
        ev = rec.events
        ax.errorbar(ev["t"] * 1e3, ev["mu"], yerr=ev["sigma"], fmt="o", ms=3, color="0.3",
                    label="record: peaks")
        ax.vlines(ev["t"] * 1e3, ev["mu"] - ev["drop"], ev["mu"], color="0.5", lw=2,
                  label="record: stress drops")
    ax.plot(t * 1e3, res.model_mu, "-", lw=1, color="C3", label="fit")
    ax.set(xlabel="time [ms]", ylabel="μ", title="record and fit")
    ax.legend(fontsize=7)
    ax = axes[0, 1]
    if rec.events is None:
        ax.plot(rec.t * 1e3, rec.mu - res.model_mu, ".", ms=2)
        ax.set(xlabel="time [ms]", ylabel="μ record − μ fit", title="residuals")
    else:
        r = res.residuals.reshape(-1, 3)
        for c, lab in enumerate(("peak time / σ_t", "peak μ / σ", "stress drop / σ")):
            ax.plot(np.arange(1, r.shape[0] + 1), r[:, c], "o-", ms=3, label=lab)
        ax.set(xlabel="event", ylabel="fit − record [σ]", title="residuals")
        ax.legend(fontsize=7)
    ax.axhline(0, color="0.5", lw=0.8)
    ax = axes[1, 0]
    corr = np.nan_to_num(res.correlation, nan=0.0)
    im = ax.imshow(corr, vmin=-1, vmax=1, cmap="RdBu_r")
    names = [k.split(".")[-1] for k in p.free]
    ax.set_xticks(range(p.n), names, rotation=45, fontsize=7)
    ax.set_yticks(range(p.n), names, fontsize=7)
    for i in range(p.n):
        for j in range(p.n):
            c = res.correlation[i, j]
            ax.text(j, i, "—" if not np.isfinite(c) else f"{c:+.2f}", ha="center",
                    va="center", fontsize=7)
    fig.colorbar(im, ax=ax, shrink=0.8)
    ax.set_title("correlation")
    ax = axes[1, 1]
    for j, key in enumerate(p.free):
        prof = res.profiles.get(key)
        if prof is None:
            continue
        xs = prof["values"] / res.values[j] if p.log[j] else prof["values"] - res.values[j]
        ax.plot(xs, prof["delta_chi2"], "o-", ms=3, label=names[j])
    ax.axhline(1.0, color="0.5", ls="--", lw=0.8)
    ax.set(xlabel="θ / θ_fit (ln keys), θ − θ_fit (others)", ylabel="Δχ² (re-minimised)",
           title="profiles" if res.profiles else "profiles (none computed)", yscale="symlog")
    if res.profiles:
        ax.legend(fontsize=7)
    fig.suptitle(f"fit of {p.scene.name} to {Path(rec.path).name}", fontsize=9)
    return savefig(fig, out, dpi=120)
