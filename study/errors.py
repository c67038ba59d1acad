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


class SweepError(Error, ValueError):
    """A sweep file that cannot run (unknown field, refused value, empty grid), or its folder."""


class ClusterError(Error):
    """The Dask cluster of a sweep cannot be reached or started."""


# --- issue 15: PROTOCOL ---


class ProtocolChangeRefusedError(ProtocolMismatchError):
    """A changed protocol changes what may not change mid-study; the message lists each field.

    What may change is `study.config.protocol.CHANGEABLE_FIELDS`;
    ``--accept-protocol-change`` does not override this refusal.
    """


# --- issue 15: STORAGE ---


class EnvironmentConflictError(StorageError):
    """A protocol's environments are already stored with other geometry."""


class UnsavedTrialError(StorageError):
    """An attempt could not be written; the message says where its data is saved and its state.

    ``rescue_path`` is the JSON rescue file (None if even that could not be
    written); ``marked_aborted`` whether the attempt is stored as aborted
    (it runs again), else it is still ``running``.
    """

    def __init__(
        self, message: str, rescue_path: str | None = None, marked_aborted: bool = False
    ) -> None:
        super().__init__(message)
        self.rescue_path = rescue_path
        self.marked_aborted = marked_aborted

    def __reduce__(self) -> tuple[type, tuple[str, str | None, bool]]:  # pickles whole
        return (type(self), (str(self), self.rescue_path, self.marked_aborted))


class RescueFileError(Error, ValueError):
    """A file given to ``study recover-unsaved`` is unreadable or not a rescue file (bad input)."""


class RescueImportError(StorageError):
    """A rescue file does not match the database's trial, or was imported already."""


# --- issue 15: CLI ---


class DatabaseLocationError(StorageError, ValueError):
    """``--db`` names what cannot be a study database: a folder, a file that is not SQLite,
    a missing folder, an unknown URL scheme (bad input: exit 2)."""


class DatabaseUnavailableError(StorageError):
    """The database cannot be used now: locked by another writer, read-only, damaged or
    truncated, its server unreachable, its driver not installed, the disk full."""


class OutputPathError(Error, ValueError):
    """An output path that cannot be right: a folder where a file goes (or the reverse), a
    parent folder that does not exist (bad input: exit 2)."""


class OutputWriteError(Error):
    """An output cannot be written: no permission, a read-only file system, a full disk, or
    a folder that is not empty (``study export`` without ``--force``)."""


class QuestionnaireError(Error, ValueError):
    """An answer a questionnaire refuses (missing item, out of range, a bad ranking)."""


class ServeError(Error, ValueError):
    """``study serve`` cannot start as asked (a public address without a token, a bad port)."""


class CalibrationError(Error, ValueError):
    """A calibration that cannot run (too few pilot trials, no DC, a bad Table I file)."""
