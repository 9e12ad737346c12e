"""What can go wrong, as exception classes; each carries the CLI exit status it maps to.

| class | exit | meaning |
|---|---|---|
| ``SceneError`` | 2 | bad input: a scene key, a command-line argument, a table file |
| ``OutputError`` | 2 | an output file that cannot be written, read, resumed or replaced |
| ``SolverError`` | 3 | the integrator could not continue (the message says when and where) |
| ``SweepError`` | 4 | a sweep finished but some of its cases did not complete |
| ``AccuracyError`` | 5 | a run is complete but its estimated error is above accuracy.target |
| ``RunInterrupted`` | 130 / 143 / 124 | SIGINT / SIGTERM / a wall-time limit or tracker stopped a run |

Every message is one line that names what was wrong, the value and what is allowed.
"""

from __future__ import annotations

import signal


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
