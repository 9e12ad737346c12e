"""Plots of an output file: stress, slip rate, and the χ(z, t) kymograph."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .output import read_output  # noqa: E402


def plot_run(path) -> list[Path]:
    """Write <stem>_stress.png, <stem>_slip_rate.png, <stem>_chi.png next to the file."""
    path = Path(path)
    d = read_output(path)
    t_ms = d["t"] * 1e3
    title = f"{d['attrs'].get('scene_name', path.stem)} ({d['attrs']['status']})"
    p = _scene_value(d, "p")
    v = _scene_value(d, "v")
    written = []

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t_ms, d["mu"] * p / 1e6, lw=1)
    ax.set(xlabel="time [ms]", ylabel="shear stress μp [MPa]", title=title)
    written.append(_save(fig, path, "stress"))

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.semilogy(t_ms, np.maximum(np.abs(d["slip_rate"]), 1e-30), lw=1, label="h⟨γ̇pl⟩")
    ax.axhline(abs(v), color="k", ls=":", lw=1, label="loading rate v")
    ax.set(xlabel="time [ms]", ylabel="slip rate [m/s]", title=title)
    ax.set_ylim(bottom=max(1e-12, np.abs(d["slip_rate"][1:]).min() / 2 if t_ms.size > 1 else 1e-12))
    ax.legend(loc="lower right")
    written.append(_save(fig, path, "slip_rate"))

    fig, ax = plt.subplots(figsize=(7, 3.5))
    z_mm = d["z"] * 1e3
    if z_mm.size == 1:
        ax.plot(t_ms, d["chi"][:, 0], lw=1)
        ax.set(xlabel="time [ms]", ylabel="χ (uniform layer)", title=title)
    else:
        mesh = ax.pcolormesh(t_ms, z_mm, d["chi"].T, shading="nearest", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label="compactivity χ")
        ax.set(xlabel="time [ms]", ylabel="z [mm]", title=title)
    written.append(_save(fig, path, "chi"))
    return written


def _scene_value(d, key):
    import tomllib

    return tomllib.loads(d["attrs"]["scene"])["loading"][key]


def _save(fig, path, what):
    out = path.with_name(f"{path.stem}_{what}.png")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def plot_compare(paths, out) -> Path:
    """Stress, slip rate and slip of several runs overlaid in one PNG (paper Fig. 4 style)."""
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    for path in paths:
        d = read_output(path)
        t_ms = d["t"] * 1e3
        label = d["attrs"].get("scene_name", Path(path).stem)
        axes[0].plot(t_ms, d["mu"] * _scene_value(d, "p") / 1e6, lw=1, label=label)
        axes[1].semilogy(t_ms, np.maximum(np.abs(d["slip_rate"]), 1e-30), lw=1)
        axes[2].plot(t_ms, d["slip"] * 1e3, lw=1)
    axes[1].axhline(abs(_scene_value(d, "v")), color="k", ls=":", lw=1)
    axes[1].set_ylim(1e-4, None)
    axes[0].set(ylabel="shear stress [MPa]")
    axes[1].set(ylabel="slip rate h⟨γ̇pl⟩ [m/s]")
    axes[2].set(ylabel="slip [mm]", xlabel="time [ms]")
    axes[0].legend()
    out = Path(out)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
