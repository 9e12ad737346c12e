"""Scene files: one schema in which every key has a default, a unit, help and a check.

A scene is a TOML file; its dotted key names (``loading.v``, ``grid.n``,
``effects.vibration.rho``, ...) are the public interface, also used by ``--set``.
``load_scene`` fills defaults, applies overrides and validates everything before any
computation; a bad value raises ``SceneError`` naming the key, the value and what is
allowed. ``python -m stzfield.scene`` prints the schema as a table.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import tomli_w


class SceneError(ValueError):
    """Invalid scene input (message names the key, the value and what is allowed)."""


@dataclass(frozen=True)
class Key:
    name: str  # dotted
    default: Any
    unit: str
    help: str
    kind: type = float
    check: Callable[[Any], bool] | None = None
    allowed: str = "any finite number"


PRESETS = {  # chosen from `stzfield bench` (README, "What accuracy costs")
    "draft": {"solver.rtol": 1e-4, "solver.atol": 1e-7, "grid.n": 64},
    "standard": {"solver.rtol": 1e-6, "solver.atol": 1e-9, "grid.n": 256},
    "reference": {"solver.rtol": 1e-9, "solver.atol": 1e-12, "grid.n": 1024},
}
METHODS = ("rodas4", "bdf", "radau", "cvode", "cvode-sparse", "cvode-dense")
PROFILES = ("uniform", "gaussian", "noise", "step", "table")
VIB_PROFILES = ("uniform", "bottom", "top", "both", "table")
SCHEDULES = ("always", "windows", "ramp", "steps")


def _pairs(x, increasing=False, windows=False, nonneg_second=False, positive=False):
    """A list of finite [a, b] pairs with the given ordering and sign constraints."""
    try:
        rows = [(float(a), float(b)) for a, b in x]
    except (TypeError, ValueError):
        return False
    if any(isinstance(v, bool) for pair in x for v in pair):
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


def _pos(x):
    return x > 0


def _nonneg(x):
    return x >= 0


def _f(name, default, unit, help, check=_pos, allowed="a finite number > 0"):
    return Key(name, default, unit, help, float, check, allowed)


MATERIAL = {  # Table 1 and Appendix C of Lieou, Elbanna & Carlson (2016)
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

KEYS: tuple[Key, ...] = (
    Key("loading.v", 0.1, "m/s", "imposed loading rate v = h γ̇ (negative unloads)"),
    _f("loading.p", 40e6, "Pa", "confining pressure p"),
    _f("loading.h", 1e-3, "m", "gouge layer thickness h"),
    _f("loading.duration", 0.02, "s", "simulated time"),
    Key("initial.mu", 0.001, "-", "initial stress ratio μ(0) = s/p"),
    _f("initial.chi", 0.18, "-", "initial compactivity χ(0): the base level of the profile"),
    Key("initial.profile", "uniform", "-",
        "shape of χ(z, 0) added to initial.chi (see stzfield.profiles)", str,
        lambda x: x in PROFILES, "one of " + ", ".join(repr(p) for p in PROFILES)),
    Key("initial.amplitude", 0.0, "-",
        "gaussian: peak Δχ; noise: RMS of Δχ; step: Δχ above initial.center",
        float, None),
    _f("initial.center", 5e-4, "m", "gaussian: centre; step: position of the step",
       _nonneg, "a finite number >= 0"),
    _f("initial.width", 5e-5, "m", "gaussian: standard deviation"),
    _f("initial.correlation_length", 5e-5, "m", "noise: correlation length"),
    Key("initial.seed", 0, "-", "noise: random seed (same seed, same field on any grid)", int,
        lambda x: x >= 0, "an integer >= 0"),
    Key("initial.table", "", "-",
        "table: text file with columns z [m], χ (χ(z, 0), replaces initial.chi)", str, None,
        "a path"),
    Key("grid.n", 1, "-", "number of cells across the layer (1 = the paper's homogeneous model)",
        int, lambda x: 1 <= x <= 1_000_000, "an integer from 1 to 1000000"),
    *(_f(f"material.{k}", d, u, h) for k, (d, u, h) in MATERIAL.items()),
    Key("effects.friction_noise.enabled", True, "-",
        "frictional noise ξ = ξ0 tanh[(τ_f γ̇pl)²] in eq. (5)", bool, None, "true or false"),
    Key("effects.vibration.enabled", False, "-", "acoustic vibration terms of eqs. (5), (A11)",
        bool, None, "true or false"),
    _f("effects.vibration.rho", 0.0, "-",
       "wall vibration intensity ρ_w in ρ(z, t) = ρ_w f(z) g(t)", _nonneg, "a finite number >= 0"),
    Key("effects.vibration.profile", "uniform", "-",
        "depth profile f(z): uniform; bottom = e^{-z/L}; top = e^{-(h-z)/L}; "
        "both = e^{-z/L} + e^{-(h-z)/L}; table", str,
        lambda x: x in VIB_PROFILES, "one of " + ", ".join(repr(p) for p in VIB_PROFILES)),
    _f("effects.vibration.length", 1e-3, "m", "attenuation length L of the profile"),
    Key("effects.vibration.profile_table", "", "-",
        "table profile: text file with columns z [m], f >= 0 (linear interpolation)", str, None,
        "a path"),
    Key("effects.vibration.schedule", "always", "-",
        "time schedule g(t): always (1); windows (1 inside, 0 outside); ramp (piecewise "
        "linear through points); steps (piecewise constant from each point on)", str,
        lambda x: x in SCHEDULES, "one of " + ", ".join(repr(p) for p in SCHEDULES)),
    Key("effects.vibration.windows", [], "s", "windows schedule: [[t_on, t_off], ...]", list,
        lambda x: _pairs(x, increasing=True, windows=True),
        "a list of [t_on, t_off] pairs with 0 <= t_on < t_off <= next t_on"),
    Key("effects.vibration.points", [], "s, -", "ramp/steps schedule: [[t, g], ...]", list,
        lambda x: _pairs(x, increasing=True, nonneg_second=True),
        "a list of [t, g] pairs, t strictly increasing from >= 0, g >= 0"),
    _f("effects.vibration.chi_tilde", 0.25, "-",
       "χ̃, steady χ of a vibrated unsheared layer, if chi_tilde_table is empty. ASSUMPTION: "
       "the paper gives χ̃(ρ) only graphically (Fig. 2); 0.25 is stzfield's default"),
    Key("effects.vibration.chi_tilde_table", [], "-",
        "χ̃(ρ) as [[ρ, χ̃], ...]: monotone (PCHIP) interpolation in log ρ, constant beyond "
        "the ends; empty: use chi_tilde", list,
        lambda x: _pairs(x, increasing=True, positive=True) and len(x) != 1,
        "empty or a list of >= 2 [ρ, χ̃] pairs, ρ > 0 strictly increasing, χ̃ > 0"),
    Key("effects.diffusion.enabled", False, "-", "compactivity diffusion ∂z(D ∂zχ)",
        bool, None, "true or false"),
    _f("effects.diffusion.length", 3.5e-4, "m",
       "ℓ in D = D0 + ℓ²|γ̇pl| (ℓ of order a grain size)", _nonneg, "a finite number >= 0"),
    _f("effects.diffusion.D0", 0.0, "m^2/s", "constant part D0 of the diffusivity",
       _nonneg, "a finite number >= 0"),
    Key("solver.method", "rodas4", "-", "time integrator (cvode = CVODE with GMRES and the "
        "structured preconditioner; cvode-sparse, cvode-dense: analytic Jacobian)", str,
        lambda x: x in METHODS, "one of " + ", ".join(repr(m) for m in METHODS)),
    Key("solver.preset", "", "-",
        "accuracy preset: draft, standard or reference; sets solver.rtol and solver.atol "
        "(and grid.n in scenes with diffusion) unless the scene sets them", str,
        lambda x: x in ("", *PRESETS), "one of '', " + ", ".join(repr(p) for p in PRESETS)),
    _f("solver.rtol", 1e-6, "-", "relative tolerance", lambda x: 1e-13 <= x <= 0.1,
       "a number from 1e-13 to 0.1"),
    _f("solver.atol", 1e-9, "-", "absolute tolerance on χ and μ (slip: atol·h [m])"),
    Key("output.path", "", "-", "output HDF5 file; empty: output/<scene name>.h5", str,
        None, "a string"),
    _f("output.dt", 0.0, "s", "regular sampling interval; 0: duration/1000",
       _nonneg, "a finite number >= 0"),
    _f("output.dmu", 0.01, "-", "also sample when μ changed by this much since the last sample"),
    _f("output.dlog_rate", 0.1, "-",
       "also sample when log10 of the slip rate changed by this much"),
)
SCHEMA = {k.name: k for k in KEYS}
SECTIONS = sorted({k.name.rsplit(".", 1)[0] for k in KEYS})


def _check(key: Key, value):
    given = value

    def fail():
        raise SceneError(
            f"scene key '{key.name}' = {given!r}: must be {key.allowed}"
            f" [{key.unit}] ({key.help})"
        )

    if key.kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail()
        value = float(value)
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
    return value


def _flatten(d, prefix=""):
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            yield from _flatten(v, name + ".")
        else:
            yield name, v


def parse_set(assignment: str) -> tuple[str, Any]:
    """'section.key=value' → (key, value); value read as TOML, else as a string."""
    if "=" not in assignment:
        raise SceneError(f"--set {assignment!r}: expected section.key=value")
    name, text = (s.strip() for s in assignment.split("=", 1))
    try:
        value = tomllib.loads(f"x = {text}")["x"]
    except tomllib.TOMLDecodeError:
        value = text
    return name, value


def as_pairs(overrides) -> list[tuple[str, Any]]:
    """Overrides as (key, value) pairs; 'section.key=value' strings are parsed."""
    return [parse_set(o) if isinstance(o, str) else tuple(o) for o in overrides]


class Scene(dict):
    """Flat mapping of every dotted key to its validated value, plus the scene's name."""

    name: str = "scene"

    def section(self, prefix: str) -> dict:
        """Keys under ``prefix`` (e.g. 'material') without the prefix."""
        p = prefix + "."
        return {k[len(p):]: v for k, v in self.items() if k.startswith(p)}

    def to_dict(self) -> dict:
        out: dict = {}
        for name, value in self.items():
            *path, leaf = name.split(".")
            d = out
            for part in path:
                d = d.setdefault(part, {})
            d[leaf] = value
        return out

    def to_toml(self) -> str:
        return tomli_w.dumps(self.to_dict())


def make_scene(data: dict | None = None, overrides=(), name="scene") -> Scene:
    """Validate a nested scene dict plus overrides ((key, value) pairs or 'key=value'
    strings); defaults fill the rest."""
    values = {k.name: k.default for k in KEYS}
    given = list(_flatten(data or {})) + as_pairs(overrides)
    for key, value in given:
        if key not in SCHEMA:
            section = key.rsplit(".", 1)[0] if "." in key else key
            near = [k for k in SCHEMA if k.startswith(section + ".")]
            allowed = ", ".join(near) if near else "sections " + ", ".join(SECTIONS)
            raise SceneError(f"unknown scene key '{key}' (value {value!r}); allowed: {allowed}")
        values[key] = _check(SCHEMA[key], value)
    if values["material.chi_hatA"] <= values["material.chi_hat0"]:
        raise SceneError(
            f"scene key 'material.chi_hatA' = {values['material.chi_hatA']!r}: must be greater "
            f"than material.chi_hat0 = {values['material.chi_hat0']!r}"
        )
    preset = PRESETS.get(values["solver.preset"], {})
    explicit = {k for k, _ in given}
    for key, value in preset.items():
        if key not in explicit and (key != "grid.n" or values["effects.diffusion.enabled"]):
            values[key] = value
    sched = values["effects.vibration.schedule"]
    need = {"windows": "effects.vibration.windows", "ramp": "effects.vibration.points",
            "steps": "effects.vibration.points"}.get(sched)
    if need and not values[need]:
        raise SceneError(f"scene key '{need}' = []: effects.vibration.schedule = '{sched}' needs "
                         "at least one entry")
    for key, kind in (("effects.vibration.profile_table", "effects.vibration.profile"),
                      ("initial.table", "initial.profile")):
        if values[kind] == "table" and not values[key]:
            raise SceneError(f"scene key '{key}' = '': {kind} = 'table' needs a file")
    scene = Scene(values)
    scene.name = name
    return scene


def load_scene(path: str | Path | None = None, overrides=()) -> Scene:
    """Read a scene TOML file (None: the embedded default scene) and validate it.

    ``overrides`` are 'section.key=value' strings or (key, value) pairs.
    """
    if path is None:
        text = (Path(__file__).parent / "default_scene.toml").read_text()
        name = "default"
    else:
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as err:
            raise SceneError(f"cannot read scene file '{path}': {err.strerror}") from None
        name = path.stem
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SceneError(f"scene file '{path or 'default'}' is not valid TOML: {err}") from None
    return make_scene(data, overrides, name)


def schema_table() -> str:
    """Markdown table of every scene key."""
    rows = ["| key | default | unit | meaning |", "|---|---|---|---|"]
    rows += [f"| `{k.name}` | `{k.default!r}` | {k.unit} | {k.help} |" for k in KEYS]
    return "\n".join(rows)


if __name__ == "__main__":
    print(schema_table())
