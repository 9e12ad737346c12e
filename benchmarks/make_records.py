"""Write the synthetic records shipped in scenarios/records/ (the test data of stzfield.fit).

Each is made by the model itself (stzfield.runner.simulate at rtol 1e-11) from a shipped
scene with some keys changed to their "true" values, sampled uniformly, with Gaussian noise
of standard deviation SIGMA on μ and 5 % log-normal noise on the slip rate (floored at 1e-12 m/s), from a fixed
seed. The header records the scene, the true values and the noise, so a fit of the shipped
scene to the record can be checked against the truth.

    python benchmarks/make_records.py
"""

from pathlib import Path

import numpy as np

import stzfield
from stzfield.records import write_event_table, write_record
from stzfield.runner import simulate

SIGMA = 1e-3
RECORDS = {  # name: (scene, true values, samples)
    "velocity_step": ("lab_velocity_step", {"material.eps0": 1.2, "material.chi_hat0": 0.32,
                                            "material.eps1": 0.25}, 600),
    "stick_slip": ("paper_fig4_unvibrated", {"material.eps0": 1.7, "material.chi_hat0": 0.28},
                   1000),
    "vibrated": ("paper_fig4_vibrated", {"material.A0": 0.015, "effects.vibration.rho": 8e-4},
                 1000),
}
OUT = Path(__file__).resolve().parents[1] / "scenarios" / "records"


def make(name, seed):
    scene_name, true, n = RECORDS[name]
    scene = stzfield.load_scene(scene_name, [("solver.rtol", 1e-11), ("solver.atol", 1e-14),
                                             *true.items()])
    t = np.linspace(0.0, scene["loading.duration"], n + 1)[1:]
    sim = simulate(scene, t)
    rng = np.random.default_rng(seed)
    mu = sim["mu"] + SIGMA * rng.standard_normal(n)
    rate = np.abs(sim["slip_rate"]) * np.exp(0.05 * rng.standard_normal(n))
    rate = np.maximum(rate, 1e-12)  # a jammed layer has γ̇pl = 0 exactly: a 1 pm/s floor
    meta = {"scene": scene_name, "true": ", ".join(f"{k}={v!r}" for k, v in true.items()),
            "noise": f"gaussian sigma {SIGMA:g} on mu, 5 % log-normal on slip_rate, seed {seed}",
            "sigma_mu": repr(SIGMA), "made by": "benchmarks/make_records.py (stzfield "
            f"{stzfield.__version__}, rtol 1e-11)"}
    return write_record(OUT / f"{name}.csv", t, mu, rate, meta=meta)


def make_events(seed, sigma_t=2e-5, sigma_mu=2e-3):
    """stick_slip_events: the event table (peak times, peak μ, stress drops) of the
    stick_slip record's true run (the extrema of μ located on the integrator's continuous
    extension), with noise σ_t, σ_μ."""
    from stzfield.diagnostics import stress_events

    scene_name, true, _ = RECORDS["stick_slip"]
    scene = stzfield.load_scene(scene_name, [("solver.rtol", 1e-11), ("solver.atol", 1e-14),
                                             *true.items()])
    sim = simulate(scene, np.linspace(0.0, scene["loading.duration"], 4001), rates=False,
                   extrema=True)
    t, mu = np.r_[sim["t"], sim["extrema"][0]], np.r_[sim["mu"], sim["extrema"][1]]
    order = np.argsort(t, kind="stable")
    peaks, mins = stress_events(t[order], mu[order])
    tp, mp, mm = t[order][peaks], mu[order][peaks], mu[order][mins]
    rng = np.random.default_rng(seed)
    n = peaks.size
    meta = {"scene": scene_name, "true": ", ".join(f"{k}={v!r}" for k, v in true.items()),
            "noise": f"gaussian sigma_t {sigma_t:g} s on t_peak, sigma_mu {sigma_mu:g} on "
            f"mu_peak and stress_drop, seed {seed}", "sigma_t": repr(sigma_t),
            "sigma_mu": repr(sigma_mu), "made by": "benchmarks/make_records.py (stzfield "
            f"{stzfield.__version__}, rtol 1e-11)"}
    return write_event_table(OUT / "stick_slip_events.csv",
                             tp + sigma_t * rng.standard_normal(n),
                             mp + sigma_mu * rng.standard_normal(n),
                             mp - mm + sigma_mu * rng.standard_normal(n), meta=meta)


if __name__ == "__main__":
    OUT.mkdir(exist_ok=True)
    for seed, name in enumerate(RECORDS):
        print(make(name, seed))
    print(make_events(len(RECORDS)))
