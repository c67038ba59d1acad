"""Errors raised by `study`: one root, a small subclass per kind of problem.

The CLI maps them to exit codes: `ProtocolError`, `ParticipantIdError`
and `SimulatedInputError` are bad input (exit 2, like a usage error); the
rest are exit 1.
"""

from __future__ import annotations


class Error(Exception):
    """Root of every error `study` raises on purpose."""


class ProtocolError(Error, ValueError):
    """A protocol file is missing, malformed or breaks a rule; the message is one line."""


class ScheduleError(Error, ValueError):
    """A schedule cannot be built or fails its balance check."""


class UnbalancedError(ScheduleError):
    """The participant count cannot be balanced; the message names the nearest counts that can."""


class ParticipantIdError(Error, ValueError):
    """A participant code does not match the pseudonymous pattern (P01, S01)."""


class SimulatedInputError(Error, ValueError):
    """Simulated input (a script) asked to run a person's trials without being allowed to."""


class StorageError(Error):
    """The study database is missing, not a study database, or in an unexpected state."""


class SchemaVersionError(StorageError):
    """The database was written with another schema version."""


class ProtocolMismatchError(Error):
    """A participant was scheduled under another protocol than the one given."""


class TrialInProgressError(StorageError):
    """A trial of this participant is running in another live process."""


class RunnerNotInstalledError(Error):
    """The requested trial runner is not available in this installation."""


class TrialAborted(Error):
    """Raised by a trial runner to end a trial as aborted; the message is the reason."""


class DeviceError(Error):
    """An input device is missing, not installed or cannot be opened."""


class SceneError(Error):
    """The simulator is not available or its window was closed."""


class WindowClosedError(SceneError):
    """The PyBullet window was closed (or the physics server went away)."""


class ParticipantConfigError(Error, ValueError):
    """A trait, a population entry or a view is invalid; the message names it and its value."""


class DryRunError(Error):
    """A dry-run that cannot start or finish (a database of another study, a participant stuck)."""
