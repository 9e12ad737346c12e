"""Time integrators of the layer system: one contract, one file per method, one registry.

Every integrator keeps the contract of ``base.Integrator``; ``METHODS`` is the one list
of methods (read by scene validation, the command line, ``bench`` and the tests), each
name mapped to its class and options. A new integrator is one file here plus one line in
``METHODS``. ``make`` builds one; ``Segmented`` runs one across switching times.

| method | file | what |
|---|---|---|
| rodas4 | rodas4.py | compiled RODAS4 (Rosenbrock, order 4(3), L-stable), O(N) bordered solves |
| bdf, radau, lsoda | scipy.py | scipy's BDF / Radau with the analytic sparse Jacobian; LSODA (finite differences) |
| cvode, cvode-sparse, cvode-dense | cvode.py | SUNDIALS CVODE: GMRES with the exact bordered preconditioner, or the analytic sparse / dense Jacobian |
| pde-rk | pde_rk.py | py-pde's explicit adaptive Runge-Kutta (a reference, not for stiff runs) |
"""

from __future__ import annotations

import importlib

METHODS = {  # name: (module, class, options)
    "rodas4": ("rodas4", "Rodas4", {}),
    "bdf": ("scipy", "ScipyIntegrator", {"method": "BDF"}),
    "radau": ("scipy", "ScipyIntegrator", {"method": "Radau"}),
    "lsoda": ("scipy", "ScipyIntegrator", {"method": "LSODA"}),
    "cvode": ("cvode", "CvodeIntegrator", {"linsolver": "gmres"}),
    "cvode-sparse": ("cvode", "CvodeIntegrator", {"linsolver": "sparse"}),
    "cvode-dense": ("cvode", "CvodeIntegrator", {"linsolver": "dense"}),
    "pde-rk": ("pde_rk", "PdeRungeKutta", {}),
}


def names() -> tuple[str, ...]:
    return tuple(METHODS)


def get(name: str):
    """(class, options) of a registered method."""
    module, cls, options = METHODS[name]
    return getattr(importlib.import_module(f".{module}", __name__), cls), options


def make(name, model, t0, y0, t_bound, rtol, atol, first_step=None):
    """The integrator ``name`` (one of ``METHODS``) for ``model`` from (t0, y0) to t_bound."""
    cls, options = get(name)
    integ = cls(model, t0, y0, t_bound, rtol=rtol, atol=atol, first_step=first_step, **options)
    integ.name = name
    return integ


def __getattr__(name):
    if name == "Segmented":
        from .segmented import Segmented

        return Segmented
    if name in ("Integrator", "integrate"):
        from . import base

        return getattr(base, name)
    raise AttributeError(name)
