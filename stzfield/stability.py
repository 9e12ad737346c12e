"""Linear stability of steady sliding: growth rates, critical stiffness, stability maps.

A steady state of the layer (``steady.steady_states``: γ̇pl(μ, χ) = v/h and S(μ, χ, ρ) = 0,
uniform in z) is perturbed by δy = (δχ(z), δμ) e^{λt}. With the local partial derivatives
S_χ, S_μ, g_χ = ∂γ̇pl/∂χ, g_μ = ∂γ̇pl/∂μ and κ = k h/p (``runner.stiffness_ratio``):

- the homogeneous mode (δχ uniform) obeys the 2×2 Jacobian of the paper's two ODEs,
  J0 = [[S_χ, S_μ], [-κ g_χ, -κ g_μ]]:
  tr J0 = S_χ - κ g_μ and det J0 = κ (S_μ g_χ - S_χ g_μ). If det J0 < 0 the state is a
  saddle, unstable at every stiffness; otherwise it is stable for κ > S_χ/g_μ, so the
  critical stiffness is k_c = p S_χ / (h g_μ) (a Hopf bifurcation; k_c = 0 when S_χ ≤ 0);
- the spatial modes (Σ δχ_i Δz_i = 0) leave ⟨γ̇pl⟩, hence μ, unchanged to first order:
  they evolve under the χ block of the layer's Jacobian alone, which on a uniform grid of
  N cells has the eigenvalues λ_m = S_χ - D (2N/h)² sin²(mπ/2N), m = 1 … N-1, D = D0 +
  ℓ² v/h (the continuum λ_m = S_χ - D (mπ/h)²). They do not depend on the stiffness:
  where S_χ > D (π/h)² the uniform state is unstable to localization at any k (the
  banding instability of Manning, Langer & Carlson 2007; Daub & Carlson 2009, PRE 80,
  066113). Their rates are computed here from the layer's own bordered Jacobian
  (``layer.LayerModel.jacobian_dense``) restricted to that invariant subspace, so they
  hold on refined grids too; the formula above is the test.

Vibration must be uniform across the layer (``effects.vibration.profile = "uniform"``), so
that the steady state is uniform; its intensity ρ is a parameter of the map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import SceneError
from .runner import build_model, fixed_grid_only, params_at
from .scene import Scene
from .steady import steady_states
from .terms import VIBRATION, local_rate
from .layer import inv_chi_tilde
from .loading import stiffness

KIND_HELP = {
    "stable": "every mode decays: steady sliding",
    "stick-slip": "the homogeneous mode grows, as a spiral or a node (k < k_c): stick-slip or slow slip",
    "saddle": "a real homogeneous mode grows (velocity strengthening turned unstable)",
    "banding": "the homogeneous mode decays but a spatial mode grows: the layer localizes",
}
KINDS = tuple(KIND_HELP)


@dataclass
class Branch:
    """One steady state and its linear stability (rates in 1/s, k_c in Pa/m)."""

    chi: float
    mu: float
    eig: np.ndarray  # the homogeneous pair of J0
    growth: float  # max Re of the homogeneous pair
    banding: float  # largest spatial growth rate (NaN on one cell)
    k_c: float  # critical stiffness of the homogeneous mode (inf for a saddle)
    partials: dict = field(default_factory=dict)

    @property
    def kind(self) -> str:
        if self.growth > 0:
            return "saddle" if self.k_c == math.inf else "stick-slip"
        if self.banding > 0:
            return "banding"
        return "stable"

    @property
    def rate(self) -> float:
        """The growth rate of the fastest mode [1/s]."""
        return self.growth if not self.banding > self.growth else self.banding


class Analysis:
    """Linear stability of one scene's layer at any (v, p, k, ρ); keeps one model."""

    def __init__(self, scene: Scene):
        if scene["effects.vibration.enabled"] and scene["effects.vibration.profile"] != "uniform":
            raise SceneError(f"scene key 'effects.vibration.profile' = "
                             f"{scene['effects.vibration.profile']!r}: the stability analysis "
                             "needs a uniform steady state; allowed: 'uniform'")
        fixed_grid_only(scene, "the stability analysis")
        self.scene = scene
        self.model = build_model(scene)
        self.model.set_segment(0.0, 1.0, 0.0)
        self.vibrated = bool(self.model.effects & VIBRATION)
        lay = self.model.layout
        if lay.n > 1:  # orthonormal basis of {Σ δχ_i Δz_i = 0}
            from scipy.linalg import null_space

            self.Q = null_space(lay.dz[None, :])
        self.k_default = stiffness(scene)
        self.rho_default = scene["effects.vibration.rho"] if self.vibrated else 0.0

    def _check(self, v, p, k, rho):
        from .scene import SCHEMA, _check

        for key, x in (("loading.v", v), ("loading.p", p), ("loading.stiffness", k),
                       ("effects.vibration.rho", rho)):
            x = x.item() if isinstance(x, np.generic) else x  # a plain repr in the message
            _check(SCHEMA[key], x)  # the scene's own range and message
            if key != "effects.vibration.rho" and not x > 0:
                raise SceneError(f"scene key '{key}' = {x!r}: the stability analysis needs "
                                 "a finite number > 0")
        if rho > 0 and not self.vibrated:
            raise SceneError(f"scene key 'effects.vibration.rho' = {rho!r}: vibration is off in "
                             "this scene; allowed: 0, or set effects.vibration.enabled = true")

    def branches(self, v=None, p=None, k=None, rho=None) -> list[Branch]:
        """Every steady state at load-point velocity v [m/s], normal stress p [Pa],
        stiffness k [Pa/m] and uniform vibration intensity ρ [-] (defaults: the scene's),
        each with its growth rates."""
        sc, m = self.scene, self.model
        v = sc["loading.v"] if v is None else v
        p = sc["loading.p"] if p is None else p
        k = self.k_default if k is None else k
        rho = self.rho_default if rho is None else rho
        self._check(v, p, k, rho)
        kappa = k * m.h / p
        m.set_pressure(params_at(sc, p), kappa)
        m.set_loading(0.0, v, 0.0)
        m.prof[:] = rho
        ich = inv_chi_tilde(rho, m.C, m.X) if self.vibrated else 0.0
        out = []
        for chi, mu in steady_states(m, v, rho=rho):
            _, S_mu, S_chi, _, g_mu, g_chi = local_rate(mu, chi, rho, ich, m.P, m.effects)
            J0 = np.array([[S_chi, S_mu], [-kappa * g_chi, -kappa * g_mu]])
            eig = np.linalg.eigvals(J0)
            det = kappa * (S_mu * g_chi - S_chi * g_mu)
            k_c = math.inf if det < 0 else max(0.0, p * S_chi / (m.h * g_mu))
            banding = math.nan
            if m.n > 1:
                y = m.layout.pack(np.full(m.n, chi), mu)
                Jc = m.jacobian_dense(y)[: m.n, : m.n]
                banding = float(np.linalg.eigvals(self.Q.T @ Jc @ self.Q).real.max())
            out.append(Branch(chi, mu, eig, float(eig.real.max()), banding, k_c,
                              dict(S_chi=S_chi, S_mu=S_mu, g_chi=g_chi, g_mu=g_mu, kappa=kappa)))
        return out


def first_branch(branches: list[Branch]) -> Branch | None:
    """The branch a map shows: the most stable one (smallest fastest growth rate)."""
    return min(branches, key=lambda b: b.rate) if branches else None


@dataclass
class StabilityMap:
    """Linear stability over a plane of v [m/s] and ``axis`` ('stiffness' [Pa/m] or 'p' [Pa]).

    ``best[j, i]`` is the most stable steady ``Branch`` at (v_i, y_j) (None where there is
    none; ``branches`` counts them all); ``kind``, ``rate`` [1/s], ``banding`` [1/s],
    ``chi``, ``mu`` and ``k_c`` [Pa/m] are its values as arrays.
    """

    v: np.ndarray
    axis: str
    y: np.ndarray
    rho: float
    kind: np.ndarray
    rate: np.ndarray
    banding: np.ndarray
    chi: np.ndarray
    mu: np.ndarray
    k_c: np.ndarray
    branches: np.ndarray
    best: np.ndarray
    scene: Scene
    kc_curve: tuple = ()  # (v, k_c) on a fine grid of v, on a stiffness map

    def point(self, j, i) -> dict:
        """The scene overrides of map point (v_i, y_j)."""
        key = "loading.stiffness" if self.axis == "stiffness" else "loading.p"
        return {"loading.v": float(self.v[i]), key: float(self.y[j])}


def positive_values(x, what) -> np.ndarray:
    """The sorted distinct values of ``x``: SceneError unless it is a non-empty list of
    finite numbers > 0."""
    try:
        arr = np.unique(np.asarray(x, dtype=float).ravel())
    except (TypeError, ValueError):
        arr = np.array([np.nan])
    if isinstance(x, str) or arr.size == 0 or not np.all(np.isfinite(arr) & (arr > 0)):
        raise SceneError(f"{what} = {x!r}: needs a non-empty list of finite numbers > 0")
    return arr


def stability_map(scene: Scene, v, y, axis="stiffness", rho=None) -> StabilityMap:
    """Linear stability of steady sliding on the plane v × y (``StabilityMap``)."""
    if axis not in ("stiffness", "p"):
        raise SceneError(f"axis {axis!r}: allowed 'stiffness' or 'p'")
    v = positive_values(v, "v [m/s]")
    y = positive_values(y, "k [Pa/m]" if axis == "stiffness" else "p [Pa]")
    an = Analysis(scene)
    shape = (y.size, v.size)
    kind = np.full(shape, "", dtype=object)
    rate, banding, chi, mu, k_c = (np.full(shape, np.nan) for _ in range(5))
    count = np.zeros(shape, dtype=int)
    best = np.full(shape, None, dtype=object)
    for j, yj in enumerate(y):
        for i, vi in enumerate(v):
            kw = {"k": yj} if axis == "stiffness" else {"p": yj}
            bs = an.branches(v=vi, rho=rho, **kw)
            count[j, i] = len(bs)
            b = best[j, i] = first_branch(bs)
            if b is None:
                kind[j, i] = "none"
                continue
            kind[j, i], rate[j, i], banding[j, i] = b.kind, b.rate, b.banding
            chi[j, i], mu[j, i], k_c[j, i] = b.chi, b.mu, b.k_c
    used_rho = an.rho_default if rho is None else rho
    curve = ()
    if axis == "stiffness":  # k_c does not depend on k: one branch set per v
        vf = np.geomspace(v.min(), v.max(), 200) if v.size > 1 else v
        kc = [min((b.k_c for b in an.branches(v=x, rho=rho)), default=np.nan) for x in vf]
        curve = (vf, np.array(kc))
    return StabilityMap(v, axis, y, float(used_rho), kind, rate, banding, chi, mu, k_c, count,
                        best, scene, curve)


# ---------------------------------------------------------------------------------
# the map checked against simulation
# ---------------------------------------------------------------------------------
SIM_HELP = {
    "steady": "the perturbation decays: steady sliding",
    "stick-slip": "it grows into slip events faster than 10 v",
    "slow slip": "it grows into oscillations whose slip rate stays below 10 v",
    "banded": "it grows and the flow localizes (localization index < 0.5)",
}
SIM_KINDS = tuple(SIM_HELP)
MARGIN = 2.0  # |Re λ| T below this: the run is too short to tell growth from decay


def dominant(b: Branch) -> complex:
    """The eigenvalue of the fastest-growing mode of a branch [1/s] (of a pair, the one
    with Im λ ≥ 0)."""
    lam = complex(b.eig[np.argmax(b.eig.real)])
    lam = complex(lam.real, abs(lam.imag))
    return complex(b.banding, 0.0) if b.banding > lam.real else lam


def envelope_rate(t, e) -> float:
    """Growth rate [1/s] of a deviation e(t) > 0: the least-squares slope of ln e through its
    local maxima (through every sample if it has fewer than three, a monotone e)."""
    inner = np.flatnonzero((e[1:-1] > e[:-2]) & (e[1:-1] >= e[2:])) + 1
    idx = inner if inner.size >= 3 else np.arange(e.size)
    return float(np.polyfit(t[idx], np.log(e[idx]), 1)[0])


def classify_run(d, chi_ss: float, mu_ss: float, v: float) -> dict:
    """What a run started near a steady state did (``SIM_HELP``).

    With the relative deviation e(t) = max(|μ - μ_ss|/|μ_ss|, max_z |χ - χ_ss|/χ_ss) and A
    its largest value over the last half of the run divided by e(0): the perturbation
    grew if A > 100, decayed if A < 0.01, and otherwise by the sign of ``sim_rate``, the
    growth rate of e over the last half (``envelope_rate``; where the run stays linear it
    is the real part of the dominant eigenvalue, the measured twin of ``rate``).
    """
    t, mu, chi = d["t"], d["mu"], d["chi"]
    e = np.maximum(np.abs(mu - mu_ss) / abs(mu_ss), np.abs(chi - chi_ss).max(axis=1) / chi_ss)
    late = t >= 0.5 * t[-1]
    A = float(e[late].max() / e[0])
    rate = envelope_rate(t[late], np.maximum(e[late], 1e-300))
    grows = A > 100 or (A >= 0.01 and rate > 0)
    peak = float(d["slip_rate"].max() / v)
    index = float(np.nanmin(d["localization_index"])) if chi.shape[1] > 1 else 0.9
    if not grows:
        kind = "steady"
    elif index < 0.5:
        kind = "banded"
    else:
        kind = "stick-slip" if peak > 10 else "slow slip"
    return {"sim_kind": kind, "amplification": A, "sim_rate": rate,
            "peak_slip_rate_over_v": peak, "localization_index": index}


@dataclass
class MapCheck:
    """A stability map and the runs that test it: one row per map point (``rows``)."""

    smap: StabilityMap
    rows: list
    summary: str  # the sweep's summary.csv
    e_folds: float = 40.0

    @property
    def decided(self) -> list:
        return [r for r in self.rows if not r["marginal"]]

    @property
    def disagreements(self) -> list:
        return [r for r in self.decided if not r["agree"]]


def perturbed_scene(scene: Scene, rho: float, point: dict, b: Branch, amplitude: float,
                    duration: float) -> tuple[Scene, list]:
    """(the base scene, the overrides) of a run from steady branch ``b`` at ``point``
    (loading keys → values) perturbed by a relative ``amplitude``: χ uniform × (1 +
    amplitude), plus amplitude·χ_ss cos(πz/h) on a layer (``initial.profile = "cosine"``),
    at constant loading and vibration, rtol 1e-11, for ``duration`` seconds."""
    layer = scene["grid.n"] > 1
    base = [("loading.schedule", "constant"), ("loading.p_schedule", "constant"),
            ("loading.oscillation_amplitude", 0.0), ("accuracy.estimate", False),
            ("accuracy.target", 0.0), ("solver.rtol", 1e-11), ("solver.atol", 1e-14),
            ("output.profile_dt", 0.0)]
    if scene["effects.vibration.enabled"]:
        base += [("effects.vibration.schedule", "always"), ("effects.vibration.rho", rho)]
    base += ([("initial.profile", "cosine"), ("initial.mode", 1)] if layer
             else [("initial.profile", "uniform")])
    case = {**point, "initial.chi": b.chi * (1 + amplitude), "initial.mu": b.mu,
            "loading.duration": duration}
    if layer:
        case["initial.amplitude"] = amplitude * b.chi
    return scene.derive(base, name=f"{scene.name}_stability"), list(case.items())


def check_map(smap: StabilityMap, out_dir, *, amplitude=1e-6, e_folds=40.0, n_workers=2,
              scheduler=None, progress=True) -> MapCheck:
    """Run every point of a map from its steady state (``perturbed_scene``) for
    ``e_folds``/|Re λ| seconds (at most 10·e_folds/|λ|; λ the fastest-growing eigenvalue
    there), as one Dask sweep
    (``sweep.sweep``: resumable, cases reused), classify each run (``classify_run``) and
    compare: linear theory and simulation agree where both say "decays" or both "grows".
    A point with |Re λ| T < MARGIN is ``marginal`` (the run cannot tell) and not counted.
    """
    from .output import read_output
    from .sweep import read_summary, sweep

    pts, vary, scene = [], {}, None
    for j in range(smap.y.size):
        for i in range(smap.v.size):
            b = smap.best[j, i]
            if b is None:
                continue
            lam = dominant(b)
            T = min(e_folds / abs(lam.real), 10 * e_folds / abs(lam))
            scene, case = perturbed_scene(smap.scene, smap.rho, smap.point(j, i), b,
                                          amplitude, T)
            for k, x in case:
                vary.setdefault(k, []).append(x)
            pts.append((j, i, lam, T))
    if scene is None:
        raise SceneError("the stability map has no steady state to check")
    from .errors import RunInterrupted

    try:
        summary = sweep(scene, vary, out_dir, zip_values=True, n_workers=n_workers,
                        scheduler=scheduler, progress=progress, overwrite=True)  # its own folder
    except RunInterrupted as err:
        raise RunInterrupted(str(err).replace("run the same sweep again", "run the same "
                                              "stability command again"), err.signum) from None
    rows = []
    for (j, i, lam, T), case in zip(pts, read_summary(summary)):
        d = read_output(case["path"])
        sim = classify_run(d, smap.chi[j, i], smap.mu[j, i], smap.v[i])
        lin_grows = lam.real > 0
        rows.append({**smap.point(j, i), "linear_kind": smap.kind[j, i], "rate": lam.real,
                     "omega": abs(lam.imag), "duration": T, **sim,
                     "marginal": abs(lam.real) * T < MARGIN,
                     "agree": lin_grows == (sim["sim_kind"] != "steady")})
    return MapCheck(smap, rows, str(summary), e_folds)


def pencil_rates(t, X, rel=1e-4) -> np.ndarray:
    """Exponents λ [1/s] of a signal that is a sum of exponentials, X[k, c] = Σ_m a_mc
    e^{λ_m t_k} on uniform times t (one column per channel): the matrix-pencil method
    (Hua & Sarkar 1990) on the block Hankel matrix of all channels, its rank set by the
    singular values above ``rel`` × the largest. Ordered by the size of each mode at the
    last time, the dominant one first (noise and harmonics are small there)."""
    X = np.asarray(X, dtype=float).reshape(len(t), -1)
    L = X.shape[0] // 2
    H = np.vstack([np.lib.stride_tricks.sliding_window_view(X[:, c], L + 1)
                   for c in range(X.shape[1])])
    U, sv, Vt = np.linalg.svd(H[:, :-1], full_matrices=False)
    r = int(np.sum(sv > rel * sv[0]))
    A = (U[:, :r].T @ H[:, 1:] @ Vt[:r].T) / sv[:r]
    lam = np.log(np.linalg.eigvals(A).astype(complex)) / (t[1] - t[0])
    s = t - t[-1]
    amp = np.linalg.lstsq(np.exp(np.outer(s, lam)), X.astype(complex), rcond=None)[0]
    return lam[np.argsort(-np.linalg.norm(amp, axis=1))]


def simulated_rate(scene: Scene, out, v=None, p=None, k=None, rho=None,
                   progress=False) -> tuple[complex, complex]:
    """(λ of linear theory, λ measured in a simulation) of the fastest mode at one point.

    The run starts from the most stable steady branch perturbed (``perturbed_scene``) by a
    relative 1e-8 where λ grows (to 1e-5) or 1e-6 where it decays (to 1e-9): χ's effect on
    the slip rate is ~10³ times larger, so the run stays linear, and solver noise (rtol
    1e-11) stays small beside it. It is sampled uniformly, and λ is measured from the
    deviations of μ and every χ_i alone (``pencil_rates`` on all but the first tenth),
    without the Jacobian. Written to ``out`` (HDF5).
    """
    from .output import read_output
    from .runner import run

    an = Analysis(scene)
    b = first_branch(an.branches(v=v, p=p, k=k, rho=rho))
    if b is None:
        raise SceneError("no steady state at this point")
    lam = dominant(b)
    amplitude = 1e-8 if lam.real > 0 else 1e-6
    T = math.log(1e3) / abs(lam.real)
    dt = T / 2000
    point = {"loading.v": v or scene["loading.v"], "loading.p": p or scene["loading.p"],
             "loading.stiffness": k or an.k_default, "output.dt": dt,
             "output.dmu": 10.0, "output.dlog_rate": 100.0}
    rho = an.rho_default if rho is None else rho
    base, case = perturbed_scene(scene, rho, point, b, amplitude, T)
    d = read_output(run(base, out, overrides=case, progress=progress, overwrite=True))
    t = d["t"]
    keep = (np.abs(t - np.rint(t / dt) * dt) < 1e-9 * T) & (t >= 0.1 * T)
    X = np.column_stack([d["mu"] - b.mu, d["chi"] - b.chi])[keep]
    got = complex(pencil_rates(t[keep], X)[0])
    return lam, complex(got.real, abs(got.imag))


# ---------------------------------------------------------------------------------
# the report: table, markdown and plot
# ---------------------------------------------------------------------------------
REPORT = ("stability.csv", "stability.md", "stability.png")


def check_report_target(out_dir, overwrite=False):
    """OutputError (before any compute) if ``out_dir`` is a file, or holds a report and
    not ``overwrite``."""
    from .output import check_result_folder

    check_result_folder(out_dir, REPORT, overwrite)


def write_report(smap: StabilityMap, out_dir, check: MapCheck | None = None,
                 argv=None, overwrite=False) -> list:
    """Write ``stability.csv`` (every map point; with ``check`` its run's class),
    ``stability.md`` (what was computed, k_c(v) on a stiffness map, the agreement) and
    ``stability.png`` (``plots.plot_stability``) into ``out_dir``; returns their paths.
    An existing report is replaced only with ``overwrite``."""
    import csv
    from pathlib import Path

    from ._version import __version__
    from .plots import plot_stability

    check_report_target(out_dir, overwrite)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ykey, yunit = ("stiffness", "Pa/m") if smap.axis == "stiffness" else ("p", "Pa")
    sims = {(r["loading.v"], r[f"loading.{ykey}"]): r for r in check.rows} if check else {}
    cols = ["v [m/s]", f"{ykey} [{yunit}]", "kind", "growth rate [1/s]",
            "banding rate [1/s]", "chi_ss", "mu_ss", "k_c [Pa/m]", "branches"]
    if check:
        cols += ["simulated", "simulated rate [1/s]", "amplification", "peak slip rate / v",
                 "marginal", "agree"]
    with open(out / "stability.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for j, y in enumerate(smap.y):
            for i, v in enumerate(smap.v):
                row = [v, y, smap.kind[j, i], smap.rate[j, i], smap.banding[j, i],
                       smap.chi[j, i], smap.mu[j, i], smap.k_c[j, i], smap.branches[j, i]]
                r = sims.get((float(v), float(y)))
                if check:
                    row += ([r["sim_kind"], r["sim_rate"], r["amplification"],
                             r["peak_slip_rate_over_v"], r["marginal"], r["agree"]]
                            if r else [""] * 6)
                w.writerow(row)
    sc = smap.scene
    lines = [f"# Stability map of scene `{sc.name}`", "",
             f"Generated by `{' '.join(argv or ['stzfield.stability.write_report'])}` on "
             f"stzfield {__version__}.", "",
             f"Steady sliding of the layer (N = {sc['grid.n']}, h = {sc['loading.h']:g} m, "
             f"ρ = {smap.rho:g}) over v = {smap.v.min():.3g} … {smap.v.max():.3g} m/s and "
             + (f"k = {smap.y.min():.3g} … {smap.y.max():.3g} Pa/m (p = {sc['loading.p']:.3g} Pa)"
                if smap.axis == "stiffness" else
                f"p = {smap.y.min():.3g} … {smap.y.max():.3g} Pa (k = "
                f"{stiffness(sc):.3g} Pa/m)")
             + ", the most stable steady branch at each point.", "",
             "| linear class | points | meaning |", "|---|---|---|"]
    for kind in (*KINDS, "none"):
        n = int(np.sum(smap.kind == kind))
        if n:
            lines.append(f"| {kind} | {n} | "
                         f"{KIND_HELP.get(kind, 'no steady state at this rate')} |")
    if smap.axis == "stiffness":
        kc = np.nanmax(np.where(np.isfinite(smap.k_c), smap.k_c, np.nan), axis=0)
        lines += ["", "| v [m/s] | k_c [Pa/m] | k_c h/G |", "|---|---|---|"]
        G_h = sc["material.G"] / sc["loading.h"]
        lines += [f"| {v:.4g} | {k:.4g} | {k / G_h:.4g} |" for v, k in zip(smap.v, kc)]
    if check:
        dec, bad = check.decided, check.disagreements
        lines += ["", f"Checked by {len(check.rows)} runs from the perturbed steady state "
                  f"(relative perturbation 1e-6, {check.e_folds:g}/|Re λ| seconds each, at most "
                  f"{10 * check.e_folds:g}/|λ|; sweep "
                  f"summary `{Path(check.summary).name}` in `{Path(check.summary).parent}`): "
                  f"**linear theory and simulation agree on {len(dec) - len(bad)} of "
                  f"{len(dec)} decided points**; {len(check.rows) - len(dec)} marginal "
                  f"(|Re λ| T < {MARGIN:g}).", "",
                  "| simulated class | runs | meaning |", "|---|---|---|"]
        for kind in SIM_KINDS:
            n = sum(r["sim_kind"] == kind for r in check.rows)
            if n:
                lines.append(f"| {kind} | {n} | {SIM_HELP[kind]} |")
        if bad:
            lines += ["", "Disagreements:", ""]
            lines += [f"- v = {r['loading.v']:.4g}, {ykey} = {r[f'loading.{ykey}']:.4g}: "
                      f"linear {r['linear_kind']} (Re λ = {r['rate']:.4g}), simulated "
                      f"{r['sim_kind']}" for r in bad]
    (out / "stability.md").write_text("\n".join(lines) + "\n")
    png = plot_stability(smap, check, out / "stability.png")
    return [out / "stability.csv", out / "stability.md", png]
