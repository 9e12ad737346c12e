"""Interrupting a run in-process at a chosen step (shared by the resume tests)."""

import os
import signal

import pytest

import stzfield


def sigterm_run(monkeypatch, scene, out, when):
    """Run ``scene`` into ``out``, sending SIGTERM to this process after the k-th accepted
    step once ``when(k, integ)`` is true (``after_each_step``); returns the RunInterrupted
    raised."""
    return sigterm_during(monkeypatch, lambda: stzfield.run(scene, out, progress=False), when)


def after_each_step(monkeypatch, action):
    """Call ``action(k, integ)`` after the k-th accepted step of every run from now on: in
    the Python path after the sampler, in the compiled one (``stepper``) after chunks of
    one step each, so the state a run stops in is the same either way. Undo with
    ``monkeypatch.undo()`` or let the test end."""
    from stzfield import sampling, stepper

    call, chunk = sampling.Sampler.__call__, stepper.Stepper.chunk
    calls = {"n": 0}

    def sampled(self, integ):
        call(self, integ)
        calls["n"] += 1
        action(calls["n"], integ)

    def chunked(self, *a, **k):
        self.max_steps = 1
        n = chunk(self, *a, **k)
        if n:
            calls["n"] += n
            action(calls["n"], self.integ)
        return n

    monkeypatch.setattr(sampling.Sampler, "__call__", sampled)
    monkeypatch.setattr(stepper.Stepper, "chunk", chunked)
    return calls


def sigterm_during(monkeypatch, call, when):
    """``call()`` (which runs a scene), SIGTERM sent as in ``sigterm_run``."""
    def action(k, integ):
        if when(k, integ):
            os.kill(os.getpid(), signal.SIGTERM)

    with monkeypatch.context() as mp:
        after_each_step(mp, action)
        with pytest.raises(stzfield.RunInterrupted) as err:
            call()
    return err.value
