"""User-facing errors and the CLI's stable exit codes.

Every error a user can cause is raised as a :class:`LidarsegError` subclass. The CLI prints its
message as one line (what is wrong, where, how to fix it) and exits with its code; the traceback is
shown only with ``--debug``.
"""

from __future__ import annotations

from enum import IntEnum


class ExitCode(IntEnum):
    """Stable process exit codes of the ``lidarseg`` executable."""

    OK = 0
    USAGE = 2
    CONFIG = 3
    DATA = 4
    BACKEND = 5
    PLUGIN = 6
    DISTRIBUTED = 7
    INTERRUPTED = 130


class LidarsegError(Exception):
    """Base class of errors caused by user input; carries the exit code."""

    exit_code: ExitCode = ExitCode.USAGE

    def __init__(self, message: str, *, hint: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.hint = hint

    def __str__(self) -> str:
        return self.one_line()

    def one_line(self) -> str:
        """The message and its fix on one line, as printed by the CLI."""
        text = " ".join(self.message.split())
        if self.hint:
            text = f"{text} ({' '.join(self.hint.split())})"
        return text


class UsageError(LidarsegError):
    """Wrong command-line use, or a capability that is not built yet."""

    exit_code = ExitCode.USAGE


class ConfigError(LidarsegError):
    """An invalid preset, override or configuration value."""

    exit_code = ExitCode.CONFIG


class DataError(LidarsegError):
    """Data missing or malformed: scans, labels, caches, checkpoints."""

    exit_code = ExitCode.DATA


class BackendError(LidarsegError):
    """A sparse backend or device that is unavailable or cannot do what was asked."""

    exit_code = ExitCode.BACKEND


class PluginError(LidarsegError):
    """A plugin that failed to load, raised only in strict mode."""

    exit_code = ExitCode.PLUGIN


class DistributedError(LidarsegError):
    """Another rank of a distributed run failed, died, hung or diverged from this one."""

    exit_code = ExitCode.DISTRIBUTED


class NotBuiltError(UsageError):
    """A subcommand whose capability lands in a later release."""
