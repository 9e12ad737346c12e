"""Scene files: one schema in which every key has a default, a unit, help and a check.

A scene is a TOML file; its dotted key names (``loading.v``, ``grid.n``,
``effects.vibration.rho``, ...) are the public interface, also used by ``--set``.
``load_scene`` fills defaults, applies overrides and validates everything before any
computation; a bad value raises ``SceneError`` naming the key, the value and what is
allowed. ``python -m stzfield.scene`` prints the schema as a table.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import tomli_w


from .errors import SceneError  # noqa: F401  (re-exported)
from .files import NAME_RULE, name_fault


@dataclass(frozen=True)
class Key:
    """One scene key: default, unit, help, type, allowed range or check, and when it is
    used (``used_when``: a predicate on the other values and its description; a key
    set explicitly where it is not used is an error)."""

    name: str  # dotted
    default: Any
    unit: str
    help: str
    kind: type = float
    check: Callable[[Any], bool] | None = None
    allowed: str = "any finite number"
    used_when: tuple | None = None
    bounds: tuple | None = None  # (lo, hi) of a float key with a physical range


PRESETS = {  # chosen from `stzfield bench` (docs/solvers.md, "What accuracy costs")
    "draft": {"solver.rtol": 1e-4, "solver.atol": 1e-7, "grid.n": 64},
    "standard": {"solver.rtol": 1e-6, "solver.atol": 1e-9, "grid.n": 256},
    "reference": {"solver.rtol": 1e-9, "solver.atol": 1e-12, "grid.n": 1024},
}
from .integrators import METHODS  # noqa: E402  (the one registry of time integrators)
PROFILES = ("uniform", "gaussian", "noise", "step", "cosine", "table")
VIB_PROFILES = ("uniform", "bottom", "top", "both", "table")
SCHEDULES = ("always", "windows", "ramp", "steps")
LOAD_SCHEDULES = ("constant", "steps", "ramp")
P_SCHEDULES = ("constant", "steps", "ramp")
PATH_KEYS = ("output.path", "initial.table", "effects.vibration.profile_table")


def _pairs(x, increasing=False, windows=False, nonneg_second=False, positive=False):
    """A list of finite [a, b] pairs of numbers with the given ordering and sign
    constraints."""
    if not all(isinstance(p, list) and len(p) == 2 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in p) for p in x):
        return False
    try:
        rows = [(float(a), float(b)) for a, b in x]
    except (OverflowError, ValueError):
        return False
    if not all(math.isfinite(a) and math.isfinite(b) for a, b in rows):
        return False
    if positive and not all(a > 0 and b > 0 for a, b in rows):
        return False
    if nonneg_second and not all(b >= 0 for _, b in rows):
        return False
    if windows:
        flat = [v for pair in rows for v in pair]
        return all(a < b for a, b in rows) and flat == sorted(flat) and (not flat or flat[0] >= 0)
    if increasing:
        firsts = [a for a, _ in rows]
        return all(a < b for a, b in zip(firsts, firsts[1:])) and (not firsts or firsts[0] >= 0)
    return True


def _r(name, default, unit, help, lo, hi, lo_open=False, used_when=None):
    """A float key with the physical range [lo, hi] ((lo, hi] if ``lo_open``)."""
    check = (lambda x: lo < x <= hi) if lo_open else (lambda x: lo <= x <= hi)
    allowed = (f"a finite number > {lo:g} and <= {hi:g}" if lo_open
               else f"a finite number from {lo:g} to {hi:g}")
    return Key(name, default, unit, help, float, check, allowed, used_when, (lo, hi))


def _when(key, values, text=None):
    """used_when: ``key`` has one of ``values``."""
    values = values if isinstance(values, tuple) else (values,)
    shown = " or ".join(repr(v).lower() if isinstance(v, bool) else repr(v) for v in values)
    return (lambda v: v[key] in values, text or f"{key} = {shown}")


VIBRATED = _when("effects.vibration.enabled", True)
DIFFUSING = _when("effects.diffusion.enabled", True)
REFINED = _when("grid.spacing", "refined")
MOVING = _when("grid.spacing", "moving")
SPACINGS = ("uniform", "refined", "moving")


MATERIAL = {  # Table 1 and Appendix C of Lieou, Elbanna & Carlson (2016); allowed: x1000 either way
    "mu1": (0.3, "-", "yield stress parameter μ1 of μ0 = μ1 + μ2 e^{1/χ} (eq. 2)"),
    "mu2": (3.7e-3, "-", "yield stress parameter μ2 (eq. 2)"),
    "a": (3.5e-4, "m", "grain size a in τ = a√(ρ_g/p)"),
    "rho_g": (1600.0, "kg/m^3", "grain material density ρ_g in τ"),
    "R0": (1.0, "-", "characteristic STZ transition rate R0 (eq. 1)"),
    "A0": (0.01, "-", "ratio of vibration intensity to work rate A0 (eq. 5)"),
    "xi0": (4e-3, "-", "maximum frictional noise strength ξ0 (eq. 6)"),
    "tau_f": (1.29e-2, "s", "frictional time scale τ_f (eq. 6)"),
    "G": (109e6, "Pa", "aggregate shear modulus G (eq. 3)"),
    "eps0": (1.5, "-", "plastic core volume per STZ ε0 (eq. 1)"),
    "epsZ": (0.5, "-", "excess volume per STZ ε_Z (eq. 1)"),
    "eps1": (0.3, "-", "effective volume expansion coefficient ε1 (eq. 5)"),
    "chi_hat0": (0.3, "-", "χ̂ as q → 0 (C1, C2)"),
    "chi_hat1": (0.02, "-", "χ̂1 of α_eff (C2)"),
    "chi_hatA": (0.33, "-", "χ̂_A of α_eff (C2), > chi_hat0"),
    "A": (2.0, "-", "A of q(χ̂) (C1)"),
    "q0": (2.0, "-", "q0 of q(χ̂) (C1): no χ̂ exists for q ≥ q0"),
}

GAUSS_STEP = _when("initial.profile", ("gaussian", "step"))
NOT_TABLE = (lambda v: v["initial.profile"] != "table", "initial.profile is not 'table'")
FRICTION = _when("effects.friction_noise.enabled", True)


def _material(k, d, u, h):
    used = VIBRATED if k == "A0" else FRICTION if k in ("xi0", "tau_f") else None
    return _r(f"material.{k}", d, u, h, d / 1e3, d * 1e3, used_when=used)


KEYS: tuple[Key, ...] = (
    _r("loading.v", 0.1, "m/s", "imposed loading rate v = h γ̇ (negative unloads)", -100.0, 100.0),
    _r("loading.p", 40e6, "Pa", "confining pressure p", 1e3, 1e10),
    _r("loading.h", 1e-3, "m", "gouge layer thickness h", 1e-6, 1.0),
    _r("loading.duration", 0.02, "s", "simulated time", 1e-9, 1e6),
    Key("loading.schedule", "constant", "-", "load-point velocity v(t): constant (loading.v); "
        "steps (loading.v until the first point, then v_i from t_i on; v = 0 holds); ramp "
        "(piecewise linear from loading.v at t = 0 through the points, constant after the "
        "last) (stzfield.loading)", str, lambda x: x in LOAD_SCHEDULES,
        "one of " + ", ".join(repr(x) for x in LOAD_SCHEDULES)),
    Key("loading.points", [], "s, m/s", "steps/ramp schedule: [[t, v], ...]", list,
        lambda x: _pairs(x, increasing=True) and all(abs(b) <= 100 for _, b in x),
        "a list of [t, v] pairs, t strictly increasing from >= 0, |v| <= 100 m/s",
        _when("loading.schedule", ("steps", "ramp"))),
    _r("loading.oscillation_amplitude", 0.0, "m/s", "amplitude A of a sinusoid added to v(t): "
       "v + A sin(2π t / loading.oscillation_period)", 0.0, 100.0),
    _r("loading.oscillation_period", 1e-3, "s", "period of the sinusoid added to v(t)", 1e-9,
       1e6, lo_open=True, used_when=(lambda v: v["loading.oscillation_amplitude"] > 0,
                                     "loading.oscillation_amplitude > 0")),
    Key("loading.p_schedule", "constant", "-", "normal stress p(t): constant (loading.p); "
        "steps (loading.p until the first point, then p_i from t_i on); ramp (piecewise "
        "linear from loading.p at t = 0 through the points, constant after the last). The "
        "shear stress μp is continuous: μ jumps by p_before/p_after at a step and gains "
        "-μṗ/p on a ramp; τ = a√(ρ_g/p) follows p",
        str, lambda x: x in P_SCHEDULES, "one of " + ", ".join(repr(x) for x in P_SCHEDULES)),
    Key("loading.p_points", [], "s, Pa", "normal-stress steps/ramp: [[t, p], ...]", list,
        lambda x: _pairs(x, increasing=True, positive=True) and all(
            1e3 <= b <= 1e10 for _, b in x),
        "a list of [t, p] pairs, t > 0 strictly increasing, 1000 <= p <= 1e10 Pa",
        _when("loading.p_schedule", ("steps", "ramp"))),
    _r("loading.stiffness", 0.0, "Pa/m", "stiffness k of the loading system, ṡ = k (v - "
       "h⟨γ̇pl⟩); 0: k = G/h, the paper's eq. (3)", 0.0, 1e18),
    _r("initial.mu", 0.001, "-", "initial stress ratio μ(0) = s/p", -10.0, 10.0),
    _r("initial.chi", 0.18, "-", "initial compactivity χ(0): the base level of the profile",
       0.005, 10.0, used_when=NOT_TABLE),
    Key("initial.profile", "uniform", "-",
        "shape of χ(z, 0) added to initial.chi (see stzfield.profiles)", str,
        lambda x: x in PROFILES, "one of " + ", ".join(repr(p) for p in PROFILES)),
    _r("initial.amplitude", 0.0, "-",
       "gaussian: peak Δχ; noise: RMS of Δχ; step: Δχ above initial.center; cosine: "
       "amplitude of the mode", -10.0, 10.0,
       used_when=_when("initial.profile", ("gaussian", "noise", "step", "cosine"))),
    _r("initial.center", 5e-4, "m", "gaussian: centre; step: position of the step (within "
       "[0, loading.h])", 0.0, 1.0, used_when=GAUSS_STEP),
    _r("initial.width", 5e-5, "m", "gaussian: standard deviation", 1e-9, 1.0,
       used_when=_when("initial.profile", "gaussian")),
    _r("initial.correlation_length", 5e-5, "m", "noise: correlation length", 1e-9, 1.0,
       used_when=_when("initial.profile", "noise")),
    Key("initial.mode", 1, "-", "cosine: mode number m of χ0 + A cos(mπz/h) (0: uniform)", int,
        lambda x: 0 <= x <= 10**6, "an integer from 0 to 1000000",
        _when("initial.profile", "cosine")),
    Key("initial.seed", 0, "-", "noise: random seed (same seed, same field on any grid)", int,
        lambda x: 0 <= x < 2**63, "an integer from 0 to 2**63 - 1",
        _when("initial.profile", "noise")),
    Key("initial.table", "", "-", "table: text file with columns z [m], χ (χ(z, 0), replaces "
        "initial.chi); relative to the scene file", str, None, "a path",
        _when("initial.profile", "table")),
    Key("grid.n", 1, "-", "number of cells across the layer (1 = the paper's homogeneous model)",
        int, lambda x: 1 <= x <= 1_000_000, "an integer from 1 to 1000000"),
    Key("grid.spacing", "uniform", "-", "uniform: N cells of h/N; refined: cells grid.refine_factor "
        "times narrower inside [grid.refine_from, grid.refine_to], graded smoothly (stzfield.layout); "
        "moving: N cells that follow the band (stzfield.moving)",
        str, lambda x: x in SPACINGS, "one of " + ", ".join(repr(x) for x in SPACINGS)),
    _r("grid.refine_from", 0.0, "m", "refined: lower end of the refined window (>= 0)", 0.0, 1.0,
       used_when=REFINED),
    _r("grid.refine_to", 0.0, "m", "refined: upper end of the refined window (<= loading.h)",
       0.0, 1.0, used_when=REFINED),
    _r("grid.refine_factor", 8.0, "-", "refined: cell width outside / inside the window", 1.0,
       1000.0, used_when=REFINED),
    _r("grid.refine_ramp", 0.0, "m", "refined: width δ of the tanh grading at each end of the "
       "window (resolve it: a few outer cells or more); 0: a quarter of the window", 0.0, 1.0, used_when=REFINED),
    _r("grid.mesh_tau", 1e-3, "s", "moving: relaxation time τ of the mesh equation MMPDE5 "
       "(stzfield.moving); smaller follows the band faster and costs more steps (0.1 ms: "
       "about 10 times more on the band scenes)", 1e-5, 1.0, used_when=MOVING),
    _r("grid.mesh_beta", 4.0, "-", "moving: monitor M = 1 + h|∂zχ|/β (capped); smaller gathers "
       "more cells where χ is steep", 1e-2, 1e3, used_when=MOVING),
    _r("grid.mesh_cap", 16.0, "-", "moving: the monitor's cap, about the largest ratio of h/N to "
       "the smallest cell; 32 took 4 times the steps of 16 on shear_band_seeded", 1.0, 64.0,
       used_when=MOVING),
    *(_material(k, d, u, h) for k, (d, u, h) in MATERIAL.items()),
    Key("effects.friction_noise.enabled", True, "-",
        "frictional noise ξ = ξ0 tanh[(τ_f γ̇pl)²] in eq. (5)", bool, None, "true or false"),
    Key("effects.vibration.enabled", False, "-", "acoustic vibration terms of eqs. (5), (A11); "
        "the other effects.vibration keys are used only when true", bool, None, "true or false"),
    _r("effects.vibration.rho", 0.0, "-",
       "wall vibration intensity ρ_w in ρ(z, t) = ρ_w f(z) g(t)", 0.0, 1.0, used_when=VIBRATED),
    Key("effects.vibration.profile", "uniform", "-",
        "depth profile f(z): uniform; bottom = e^{-z/L}; top = e^{-(h-z)/L}; "
        "both = e^{-z/L} + e^{-(h-z)/L}; table", str,
        lambda x: x in VIB_PROFILES, "one of " + ", ".join(repr(p) for p in VIB_PROFILES),
        VIBRATED),
    _r("effects.vibration.length", 1e-3, "m", "attenuation length L of the profile", 0.0, 1e3,
       lo_open=True, used_when=_when("effects.vibration.profile", ("bottom", "top", "both"))),
    Key("effects.vibration.profile_table", "", "-",
        "table profile: text file with columns z [m], f >= 0 (linear interpolation); relative "
        "to the scene file", str, None, "a path", _when("effects.vibration.profile", "table")),
    Key("effects.vibration.schedule", "always", "-",
        "time schedule g(t): always (1); windows (1 inside, 0 outside); ramp (piecewise "
        "linear through points); steps (piecewise constant from each point on)", str,
        lambda x: x in SCHEDULES, "one of " + ", ".join(repr(p) for p in SCHEDULES), VIBRATED),
    Key("effects.vibration.windows", [], "s", "windows schedule: [[t_on, t_off], ...]", list,
        lambda x: _pairs(x, increasing=True, windows=True),
        "a list of [t_on, t_off] pairs with 0 <= t_on < t_off <= next t_on",
        _when("effects.vibration.schedule", "windows")),
    Key("effects.vibration.points", [], "s, -", "ramp/steps schedule: [[t, g], ...]", list,
        lambda x: _pairs(x, increasing=True, nonneg_second=True),
        "a list of [t, g] pairs, t strictly increasing from >= 0, g >= 0",
        _when("effects.vibration.schedule", ("ramp", "steps"))),
    _r("effects.vibration.chi_tilde", 0.25, "-",
       "χ̃, steady χ of a vibrated unsheared layer, if chi_tilde_table is empty. ASSUMPTION: "
       "the paper gives χ̃(ρ) only graphically (Fig. 2); 0.25 is stzfield's default",
       0.01, 10.0, used_when=(lambda v: v["effects.vibration.enabled"]
                              and not v["effects.vibration.chi_tilde_table"],
                              "effects.vibration.enabled = true and an empty "
                              "effects.vibration.chi_tilde_table")),
    Key("effects.vibration.chi_tilde_table", [], "-",
        "χ̃(ρ) as [[ρ, χ̃], ...]: monotone (PCHIP) interpolation in log ρ, constant beyond "
        "the ends; empty: use chi_tilde", list,
        lambda x: _pairs(x, increasing=True, positive=True) and len(x) != 1
        and all(0.01 <= c <= 10 for _, c in x),
        "empty or a list of >= 2 [ρ, χ̃] pairs, ρ > 0 strictly increasing, 0.01 <= χ̃ <= 10",
        VIBRATED),
    Key("effects.diffusion.enabled", False, "-", "compactivity diffusion ∂z(D ∂zχ); the other "
        "effects.diffusion keys are used only when true", bool, None, "true or false"),
    _r("effects.diffusion.length", 3.5e-4, "m",
       "ℓ in D = D0 + ℓ²|γ̇pl| (ℓ of order a grain size)", 0.0, 1.0,
       used_when=DIFFUSING),
    _r("effects.diffusion.D0", 0.0, "m^2/s", "constant part D0 of the diffusivity", 0.0, 1.0,
       used_when=DIFFUSING),
    Key("solver.method", "rodas4", "-", "time integrator (stzfield.integrators: cvode = CVODE "
        "with GMRES and the structured preconditioner; cvode-sparse, cvode-dense: analytic "
        "Jacobian; lsoda: finite differences; pde-rk: py-pde's explicit Runge-Kutta)", str,
        lambda x: x in METHODS, "one of " + ", ".join(repr(m) for m in METHODS)),
    Key("solver.preset", "", "-",
        "accuracy preset: draft, standard or reference; sets solver.rtol and solver.atol "
        "(and grid.n in scenes with diffusion) unless the scene sets them; given as an "
        "override (--set, a sweep's --vary) over a file that sets them, the preset's values "
        "win unless the overrides set them too", str,
        lambda x: x in ("", *PRESETS), "one of '', " + ", ".join(repr(p) for p in PRESETS)),
    _r("solver.rtol", 1e-6, "-", "relative tolerance", 1e-13, 0.01),
    _r("solver.atol", 1e-9, "-", "absolute tolerance on χ and μ (slip: atol·h [m])", 1e-20, 1e-4),
    Key("output.path", "", "-", "output HDF5 file (.h5 or .hdf5), relative to the scene file; "
        "empty: output/<scene name>[__<--set values>].h5", str,
        lambda v: v == "" or name_fault(v) is None, "'' or " + NAME_RULE),
    _r("output.dt", 0.0, "s", "regular sampling interval (<= loading.duration); 0: duration/1000",
       0.0, 1e6),
    _r("output.dmu", 0.01, "-", "also sample when μ changed by this much since the last sample",
       1e-9, 10.0),
    _r("output.dlog_rate", 0.1, "-",
       "also sample when log10 of the slip rate changed by this much", 1e-6, 100.0),
    _r("output.profile_dt", 0.0, "s", "0: χ(z) and γ̇pl(z) at every sample; > 0: only at the "
       "first regular sample (output.dt) at or after each multiple of it, at switching times "
       "and at the end; other samples keep their scalars (NaN profile rows; docs/output.md)",
       0.0, 1e6),
    Key("accuracy.estimate", False, "-", "estimate the time and space error of every event "
        "measure, μ(t) and the final χ(z) from companion runs (stzfield.accuracy; costs "
        "up to 2.5 times the run at N = 1, 2 to 9 times for a layer; on a moving mesh more, "
        "as its steps grow faster than N)", bool, None, "true or false"),
    _r("accuracy.target", 0.0, "-", "0, or the largest relative error allowed for the event "
       "measures (times, peak μ, stress drop, peak slip rate, duration, band width): the run "
       "tightens solver.rtol and refines grid.n until the estimate meets it", 0.0, 0.1),
    Key("accuracy.max_refinements", 4, "-", "refinements allowed to meet accuracy.target",
        int, lambda x: 0 <= x <= 10, "an integer from 0 to 10",
        (lambda v: v["accuracy.target"] > 0, "accuracy.target > 0")),
)
SCHEMA = {k.name: k for k in KEYS}
SECTIONS = sorted({k.name.rsplit(".", 1)[0] for k in KEYS})


def _absolute(key, value):
    """A path given on the command line, made absolute (relative to the current folder),
    so it means the same in a case file of a sweep; other values pass."""
    if key in PATH_KEYS and isinstance(value, str) and value and "\x00" not in value:
        return _as_given(value, Path(value).absolute())
    return value


def _as_given(value: str, path: Path) -> str:
    """``path`` as text, with the trailing '/' of ``value`` kept (a folder's name, which the
    key's check refuses; Path would drop it)."""
    return str(path) + "/" if value.endswith("/") else str(path)


def _check(key: Key, value):
    given = value

    def fail():
        shown = repr(given) if len(repr(given)) <= 60 else repr(given)[:57] + "..."
        raise SceneError(
            f"scene key '{key.name}' = {shown}: must be {key.allowed}"
            f" [{key.unit}] ({key.help})"
        )

    if key.kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail()
        try:
            value = float(value)
        except OverflowError:
            fail()
        if not math.isfinite(value):
            fail()
    elif key.kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail()
    elif key.kind is list:
        if not isinstance(value, list):
            fail()
        value = [list(map(float, pair)) for pair in value] if key.check(value) else fail()
        return value
    elif not isinstance(value, key.kind):
        fail()
    if key.check is not None and not key.check(value):
        fail()
    if key.name in PATH_KEYS:
        try:
            size = len(value.encode())
        except UnicodeError:  # bytes no character stands for: a run records its scene as text
            size = math.inf
        if "\x00" in value or size > 4000:
            raise SceneError(f"scene key '{key.name}': a path in UTF-8 text without NUL "
                             "characters, at most 4000 bytes long")
    return value


def _flatten(d, prefix=""):
    """(dotted name, value) of every leaf of nested dicts, in order (no recursion: a scene
    file may nest sections thousands deep)."""
    stack = [(prefix, iter(d.items()))]
    while stack:
        pre, items = stack[-1]
        for k, v in items:
            if isinstance(v, dict):
                stack.append((f"{pre}{k}.", iter(v.items())))
                break
            yield f"{pre}{k}", v
        else:
            stack.pop()


def parse_set(assignment: str) -> tuple[str, Any]:
    """'section.key=value' → (key, value); value read as TOML, else as a string."""
    if not isinstance(assignment, str) or "=" not in assignment:
        raise SceneError(f"--set {assignment!r}: expected section.key=value")
    name, text = (s.strip() for s in assignment.split("=", 1))
    try:
        value = tomllib.loads(f"x = {text}")["x"]
    except (tomllib.TOMLDecodeError, ValueError, RecursionError):
        value = text
    return name, value


def as_pairs(overrides) -> list[tuple[str, Any]]:
    """Overrides as (key, value) pairs: 'section.key=value' strings (parsed), (key, value)
    pairs, or a {key: value} dict; None for none."""
    if overrides is None:
        return []
    if isinstance(overrides, dict):
        overrides = list(overrides.items())
    if isinstance(overrides, (str, bytes)) or (isinstance(overrides, tuple) and len(overrides) == 2
                                               and isinstance(overrides[0], str)
                                               and "=" not in overrides[0]):
        overrides = [overrides]
    if not isinstance(overrides, (list, tuple)):
        raise SceneError(f"overrides = {overrides!r}: a list of 'section.key=value' strings or "
                         "(key, value) pairs, or a {key: value} dict")
    out = []
    for o in overrides:
        if isinstance(o, str):
            out.append(parse_set(o))
        elif isinstance(o, (tuple, list)) and len(o) == 2 and isinstance(o[0], str):
            out.append(tuple(o))
        else:
            raise SceneError(f"override {o!r}: expected 'section.key=value' or (key, value)")
    return out


class Scene(dict):
    """Flat mapping of every dotted key to its validated value, plus the scene's name.

    ``given`` holds the (key, value) pairs set in the scene file, ``overrides`` those set
    on top of it (``--set``): ``derive`` builds a variant.
    """

    name: str = "scene"
    given: tuple = ()
    overrides: tuple = ()
    preset_set: tuple = ()  # keys an overriding solver.preset set over the file's values

    def section(self, prefix: str) -> dict:
        """Keys under ``prefix`` (e.g. 'material') without the prefix."""
        p = prefix + "."
        return {k[len(p):]: v for k, v in self.items() if k.startswith(p)}

    def to_dict(self, only_given: bool = False) -> dict:
        """The nested dict of every key, or (``only_given``) of the keys set in the file
        and overrides that the scene uses, with the values an overriding preset gave them
        (written out, the preset and the file's keys would stand side by side, and the
        file's would win)."""
        if not only_given:
            return _nest(self.items())
        given = {k: v for k, v in (*self.given, *self.overrides) if used(self, k)}
        given.update((k, self[k]) for k in self.preset_set)
        return _nest(given.items())

    def to_toml(self, only_given: bool = False) -> str:
        return tomli_w.dumps(self.to_dict(only_given))

    def derive(self, overrides, name: str | None = None, strict: bool = True) -> "Scene":
        """This scene with more overrides (validated as if given on the command line;
        ``strict`` as for ``make_scene``)."""
        return make_scene(_nest(self.given), [*self.overrides, *as_pairs(overrides)],
                          name or self.name, strict)


def _nest(items) -> dict:
    """The nested dict of (dotted key, value) items."""
    out: dict = {}
    for name, value in items:
        *path, leaf = name.split(".")
        d = out
        for part in path:
            d = d.setdefault(part, {})
        d[leaf] = value
    return out


def _unknown(key, value):
    section = key.rsplit(".", 1)[0] if "." in key else key
    near = [k for k in SCHEMA if k.startswith(section + ".")]
    allowed = ", ".join(near) if near else "sections " + ", ".join(SECTIONS)
    shown = repr(value) if len(repr(value)) <= 40 else repr(value)[:37] + "..."
    key = key if len(key) <= 60 else key[:57] + "..."
    return SceneError(f"unknown scene key '{key}' (value {shown}); allowed: {allowed}")


def _unused(v: dict, explicit: set):
    """A key set to a value other than its default must be used (a full scene, every key
    at its default where unused, still loads)."""
    for key in explicit:
        rule = SCHEMA[key].used_when
        if rule is not None and not rule[0](v) and v[key] != SCHEMA[key].default:
            raise SceneError(f"scene key '{key}' = {v[key]!r} is set but not used: it needs "
                             f"{rule[1]} (remove the key or change that setting)")


def used(v: dict, key: str) -> bool:
    """Whether the scene values ``v`` use ``key``."""
    rule = SCHEMA[key].used_when
    return rule is None or rule[0](v) or v[key] == SCHEMA[key].default


def _moving_checks(v: dict):
    """What the moving mesh (``stzfield.moving``) does not simulate: other methods than
    rodas4, one cell."""
    if v["grid.n"] < 2:
        raise SceneError("scene key 'grid.n' = 1: grid.spacing = 'moving' needs at least 2 cells")
    if v["solver.method"] != "rodas4":
        raise SceneError(f"scene key 'solver.method' = {v['solver.method']!r}: grid.spacing = "
                         "'moving' is integrated by rodas4 only; use 'rodas4'")


def _cross_checks(v: dict, explicit: set):
    """Rules between keys: every key in ``explicit`` is used (``_unused``), positions lie
    in the layer, the schedule starts before the end, ..."""
    _unused(v, explicit)
    h = v["loading.h"]
    if v["material.chi_hatA"] <= v["material.chi_hat0"]:
        raise SceneError(f"scene key 'material.chi_hatA' = {v['material.chi_hatA']!r}: must be "
                         f"greater than material.chi_hat0 = {v['material.chi_hat0']!r}")
    if v["initial.profile"] in ("gaussian", "step") and v["initial.center"] > h:
        raise SceneError(f"scene key 'initial.center' = {v['initial.center']!r} m: must lie in "
                         f"the layer, 0 <= z <= loading.h = {h!r} m")
    if v["grid.spacing"] == "refined":
        a, b = v["grid.refine_from"], v["grid.refine_to"]
        if not a < b <= h:
            raise SceneError(f"scene key 'grid.refine_to' = {b!r} m: the refined window must "
                             f"satisfy grid.refine_from = {a!r} m < grid.refine_to <= "
                             f"loading.h = {h!r} m")
        if v["grid.n"] < 2:
            raise SceneError("scene key 'grid.n' = 1: grid.spacing = 'refined' needs at least 2 "
                             "cells")
        if v["initial.profile"] == "noise":
            raise SceneError("scene key 'initial.profile' = 'noise': the noise field is built on "
                             "uniform cells; use grid.spacing = 'uniform'")
    if v["grid.spacing"] == "moving":
        _moving_checks(v)
    T = v["loading.duration"]
    if v["loading.schedule"] != "constant":
        if not v["loading.points"]:
            raise SceneError(f"scene key 'loading.points' = []: loading.schedule = "
                             f"'{v['loading.schedule']}' needs at least one [t, v] point")
        if v["loading.points"][-1][0] >= T:
            raise SceneError(f"scene key 'loading.points' = {v['loading.points']!r}: the last "
                             f"point, t = {v['loading.points'][-1][0]!r} s, is not before "
                             f"loading.duration = {T!r} s")
    for key, on in (("loading.points", v["loading.schedule"] != "constant"),
                    ("loading.p_points", v["loading.p_schedule"] != "constant")):
        times = [0.0, *(t for t, _ in v[key])] if on else []
        gaps = [b - a for a, b in zip(times, times[1:]) if b > 0]
        if gaps and min(gaps) < 1e-9 * T:
            raise SceneError(f"scene key '{key}' = {v[key]!r}: switching times must be at least "
                             f"1e-9 × loading.duration = {1e-9 * T:.3g} s apart (and from t = 0)")
    if v["loading.p_schedule"] != "constant":
        pts, sched = v["loading.p_points"], v["loading.p_schedule"]
        if not pts:
            raise SceneError(f"scene key 'loading.p_points' = []: loading.p_schedule = "
                             f"'{sched}' needs at least one [t, p] point")
        if pts[-1][0] >= T:
            raise SceneError(f"scene key 'loading.p_points' = {pts!r}: the last point, t = "
                             f"{pts[-1][0]!r} s, is not before loading.duration = {T!r} s")
    if v["output.profile_dt"] > T:
        raise SceneError(f"scene key 'output.profile_dt' = {v['output.profile_dt']!r} s: must be "
                         f"<= loading.duration = {T!r} s (0: every sample keeps its profiles)")
    if v["output.dt"] > T:
        raise SceneError(f"scene key 'output.dt' = {v['output.dt']!r} s: must be <= "
                         f"loading.duration = {T!r} s (0: duration/1000)")
    if v["effects.vibration.enabled"]:
        sched = v["effects.vibration.schedule"]
        need = {"windows": "effects.vibration.windows", "ramp": "effects.vibration.points",
                "steps": "effects.vibration.points"}.get(sched)
        if need and not v[need]:
            raise SceneError(f"scene key '{need}' = []: effects.vibration.schedule = '{sched}' "
                             "needs at least one entry")
        if need and v[need][0][0] >= T:
            raise SceneError(f"scene key '{need}' = {v[need]!r}: the schedule starts at "
                             f"t = {v[need][0][0]!r} s, after loading.duration = {T!r} s")
        rho_w = v["effects.vibration.rho"]
        if need == "effects.vibration.points" and rho_w * max(g for _, g in v[need]) > 1.0:
            raise SceneError(f"scene key 'effects.vibration.points' = {v[need]!r}: ρ_w g(t) must "
                             f"stay <= 1 (the range of ρ), so g <= 1/effects.vibration.rho = "
                             f"{1.0 / rho_w:.6g}")
    for key, kind in (("effects.vibration.profile_table", "effects.vibration.profile"),
                      ("initial.table", "initial.profile")):
        if v[kind] == "table" and not v[key] and (kind == "initial.profile"
                                                  or v["effects.vibration.enabled"]):
            raise SceneError(f"scene key '{key}' = '': {kind} = 'table' needs a file")


COMPANION_TIGHTEN = 10.0  # the error estimate's companion runs at rtol/10, atol/10 (accuracy)


def _companion_tolerances(v: dict):
    """SceneError if the error estimate's companion tolerances leave the keys' ranges."""
    for key in ("solver.rtol", "solver.atol"):
        lo = SCHEMA[key].bounds[0]
        if v[key] / COMPANION_TIGHTEN < lo:
            what = "accuracy.estimate" if v["accuracy.estimate"] else "accuracy.target"
            raise SceneError(f"scene key '{key}' = {v[key]!r}: {what} compares the run with "
                             f"one at {key.split('.')[1]}/{COMPANION_TIGHTEN:g}, which must be "
                             f">= {lo:g}; it needs {key} >= {lo * COMPANION_TIGHTEN:g}")


def make_scene(data: dict | None = None, overrides=(), name="scene", strict: bool = True) -> Scene:
    """Validate a nested scene dict plus overrides ((key, value) pairs or 'key=value'
    strings); defaults fill the rest. ``strict=False`` skips the rule that every key
    set is used (for the full scenes stored in output files)."""
    if data is not None and not isinstance(data, dict):
        raise SceneError(f"a scene is a table of sections, not {type(data).__name__}")
    values = {k.name: k.default for k in KEYS}
    try:
        in_file = list(_flatten(data or {}))
    except RecursionError:
        raise SceneError("a scene's sections are nested too deeply") from None
    over = [(k, _absolute(k, v)) for k, v in as_pairs(overrides)]
    for key, value in in_file:
        if key not in SCHEMA:
            raise _unknown(key, value)
        values[key] = _check(SCHEMA[key], value)
    file_values = {k: values[k] for k, _ in in_file}  # before the overrides (``derive``)
    if strict:  # a file's keys must be used by the file itself ...
        _unused(values, {k for k, _ in in_file})
    for key, value in over:
        if key not in SCHEMA:
            raise _unknown(key, value)
        values[key] = _check(SCHEMA[key], value)
    given = in_file + over
    explicit = {k for k, _ in given}
    # ... and an override by the final scene (an override that switches a file's profile
    # or effect off leaves that file's keys unused on purpose)
    _cross_checks(values, {k for k, _ in over} if strict else set())
    # a key set where the preset is set, or above (an override), is the scene's own
    preset = PRESETS.get(values["solver.preset"], {})
    overriding = "solver.preset" in dict(over)
    own = {k for k, _ in over} if overriding else explicit
    preset_set = []
    for key, value in preset.items():
        if key not in own and (key != "grid.n" or values["effects.diffusion.enabled"]):
            values[key] = value
            preset_set.append(key)
    if strict and (values["accuracy.estimate"] or values["accuracy.target"] > 0):
        _companion_tolerances(values)
    scene = Scene(values)
    scene.name = name
    scene.given = tuple(file_values.items())
    scene.overrides = tuple((k, values[k]) for k in dict(over))
    scene.preset_set = tuple(preset_set) if overriding else ()
    return scene


def variant_name(base: str, overrides=()) -> str:
    """File-name-safe name of a scene variant: base__key=value__... (leaf key names unless
    two overridden keys share one), shortened with a hash beyond 120 characters."""
    import hashlib
    import re

    pairs = as_pairs(overrides)
    leaves = [k.rsplit(".", 1)[-1] for k, _ in pairs]
    names = leaves if len(set(leaves)) == len(leaves) else [k for k, _ in pairs]
    parts = [f"{k}={v}" for k, (_, v) in zip(names, pairs)]
    name = re.sub(r"[^A-Za-z0-9_.=+-]", "_", "__".join([base, *parts]))
    if len(name) > 120:
        digest = hashlib.sha256(repr(pairs).encode()).hexdigest()[:12]
        name = f"{re.sub(r'[^A-Za-z0-9_.=+-]', '_', base)[:80]}__{digest}"
    return name


def shipped_scenes() -> Path:
    """The folder of the scenes that come with the package (``scenarios/`` of the
    repository, installed as package data)."""
    from importlib.resources import files

    return Path(str(files("stzfield.scenarios")))


def load_scene(path: str | Path | None = None, overrides=()) -> Scene:
    """Read a scene TOML file (None: the embedded default scene) and validate it.

    ``path`` may also be the name of a shipped scene (``stzfield scenes`` lists them), e.g.
    ``"shear_band_seeded"``, if no such file exists. ``overrides`` are 'section.key=value'
    strings or (key, value) pairs. Paths in the file (output.path and tables) are
    relative to the file's folder; paths in overrides are relative to the current folder.
    """
    if path is not None and not isinstance(path, (str, os.PathLike)) or path == "":
        raise SceneError(f"scene {path!r}: a TOML file's path or a shipped scene's name "
                         "(stzfield scenes), or None for the default scene")
    if path is not None and not Path(path).exists() and not str(path).endswith(".toml") \
            and Path(path).name == str(path) and (shipped_scenes() / f"{path}.toml").is_file():
        path = shipped_scenes() / f"{path}.toml"
    if path is None:
        text = (Path(__file__).parent / "default_scene.toml").read_text()
        name = "default"
    else:
        path = Path(path)
        if path.is_dir():
            raise SceneError(f"scene file '{path}' is a directory")
        if path.exists() and not path.is_file():
            raise SceneError(f"scene file '{path}' is not a regular file (a pipe or a device)")
        try:
            text = path.read_text(encoding="utf-8-sig")  # an editor's BOM is not TOML
        except OSError as err:
            shipped = (", nor a shipped scene (stzfield scenes lists them)"
                       if not path.exists() and path.name == str(path) else "")
            raise SceneError(f"cannot read scene file '{path}': {err.strerror}{shipped}") from None
        except UnicodeDecodeError as err:
            raise SceneError(f"scene file '{path}' is not UTF-8 text (byte {err.start}); "
                             "a scene is a TOML file") from None
        name = path.stem
    try:
        data = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, RecursionError) as err:
        raise SceneError(f"scene file '{path or 'default'}' is not valid TOML: {err}") from None
    if path is not None:
        for key, value in _flatten(data):
            if key in PATH_KEYS and isinstance(value, str) and value:
                *sections, leaf = key.split(".")
                d = data
                for part in sections:
                    d = d[part]
                d[leaf] = _as_given(value, (path.parent / value).absolute()) \
                    if not Path(value).is_absolute() else value
    return make_scene(data, overrides, name)


def schema_table() -> str:
    """Markdown table of every scene key: default, unit, what is allowed, meaning (and
    when the key is used)."""
    rows = ["| key | default | unit | allowed | meaning |", "|---|---|---|---|---|"]
    for k in KEYS:
        used = f" Used when {k.used_when[1]}." if k.used_when else ""
        rows.append(f"| `{k.name}` | `{k.default!r}` | {k.unit} | {k.allowed} | {k.help}.{used} |"
                    .replace("..", ".").replace(").", ")."))
    return "\n".join(rows)


if __name__ == "__main__":
    print(schema_table())
