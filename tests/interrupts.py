"""Interrupting a run in-process at a chosen step (shared by the resume tests)."""

import os
import signal

import pytest

import stzfield


def sigterm_run(monkeypatch, scene, out, when):
    """Run ``scene`` into ``out``, sending SIGTERM to this process from the sampler after the
    k-th accepted step once ``when(k, integ)`` is true; returns the RunInterrupted raised
    (the sampler is restored)."""
    return sigterm_during(monkeypatch, lambda: stzfield.run(scene, out, progress=False), when)


def sigterm_during(monkeypatch, call, when):
    """``call()`` (which runs a scene), SIGTERM sent as in ``sigterm_run``."""
    from stzfield import sampling

    orig = sampling.Sampler.__call__
    calls = {"n": 0}

    def patched(self, integ):
        orig(self, integ)
        calls["n"] += 1
        if when(calls["n"], integ):
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(sampling.Sampler, "__call__", patched)
    try:
        with pytest.raises(stzfield.RunInterrupted) as err:
            call()
    finally:
        monkeypatch.setattr(sampling.Sampler, "__call__", orig)
    return err.value
