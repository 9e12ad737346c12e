"""What can go wrong, as exception classes; each carries the CLI exit status it maps to.

| class | exit | meaning |
|---|---|---|
| ``SceneError`` | 2 | bad input: a scene key, a command-line argument, a table file |
| ``OutputError`` | 2 | an output file that cannot be written, read, resumed or replaced |
| ``SolverError`` | 3 | the integrator could not continue (the message says when and where) |
| ``SweepError`` | 4 | a sweep finished but some of its cases did not complete |
| ``AccuracyError`` | 5 | a run is complete but its estimated error is above accuracy.target |
| ``RunInterrupted`` | 130 / 143 / 124 | SIGINT / SIGTERM / a wall-time limit, the output size limit or a tracker stopped a run |

Every message is one line that names what was wrong, the value and what is allowed.
"""

from __future__ import annotations

import signal
import sys


class StzfieldError(Exception):
    """Base of stzfield's user-facing errors."""

    exit_code = 1


class SceneError(StzfieldError, ValueError):
    """Invalid scene input (message names the key, the value and what is allowed)."""

    exit_code = 2


class OutputError(StzfieldError, OSError):
    """An output file that is missing, foreign, damaged, locked or not writable."""

    exit_code = 2


class RecordError(StzfieldError, ValueError):
    """A measured record that cannot be fitted (``records``): the message names the problem."""

    exit_code = 2


class SolverError(StzfieldError, RuntimeError):
    """The integrator could not continue; the message says when and where."""

    exit_code = 3


class SweepError(StzfieldError, RuntimeError):
    """Some cases of a sweep failed (the summary is still written: ``summary``)."""

    exit_code = 4

    def __init__(self, message: str, summary=None):
        super().__init__(message)
        self.summary = summary


class AccuracyError(StzfieldError, RuntimeError):
    """A run is complete but its estimated error is above accuracy.target (the file holds
    the run and its estimate); from a sweep, ``summary`` is its summary.csv."""

    exit_code = 5

    def __init__(self, message: str, summary=None):
        super().__init__(message)
        self.summary = summary


class RunInterrupted(KeyboardInterrupt):
    """A run stopped early by SIGINT, SIGTERM or a wall-time limit, after storing its
    last accepted state. A KeyboardInterrupt, so that notebooks treat it as Ctrl-C."""

    def __init__(self, message: str, signum: int | None = None):
        super().__init__(message)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum if self.signum else 124


def signal_name(signum: int | None) -> str:
    return signal.Signals(signum).name if signum else "wall-time limit"


SWALLOWED: list[KeyboardInterrupt] = []  # to raise again: see redeliver_swallowed_interrupts


def redeliver_swallowed_interrupts():
    """Make an interrupt that C code swallowed come again, 10 ms later.

    A signal handler runs at the next line of Python, and when that line is in a callback
    that C code called (numba's compiler calls llvmlite's object-cache hooks while it
    compiles the kernels) the KeyboardInterrupt it raises is swallowed: Python prints
    "Exception ignored ... Traceback" and goes on as if no signal had come. This hook takes
    such an interrupt instead of printing it and raises it again from SIGALRM, at the first
    line of Python after the callback (again and again while it lands in callbacks). A
    run's own handler (``runner._Stop``) takes a pending one over as its stop flag."""
    previous = sys.unraisablehook

    def unraisable(u):
        if isinstance(u.exc_value, KeyboardInterrupt):
            SWALLOWED[:] = [u.exc_value]
            signal.setitimer(signal.ITIMER_REAL, 0.01)
        else:
            previous(u)

    def again(signum, frame):
        if SWALLOWED:
            raise SWALLOWED.pop()

    signal.signal(signal.SIGALRM, again)
    sys.unraisablehook = unraisable
