"""Typed errors of fgloc.

Library code raises these; the CLI maps them to one line and an exit code.
"""

from __future__ import annotations


class FglocError(Exception):
    """Base class of every error fgloc raises on purpose."""

    exit_code = 1


class RecordError(FglocError):
    """One log record is malformed: the reason says which field and why."""


class LogFormatError(FglocError):
    """A log file breaks the format (strict mode, or unreadable): names the file and line."""

    exit_code = 2

    def __init__(self, path: str, line_no: int, reason: str) -> None:
        super().__init__(f"{path}:{line_no}: {reason}")
        self.path = path
        self.line_no = line_no
        self.reason = reason


class NoAnchorsError(FglocError):
    """The log has nothing to fix the frame: no anchor and no absolute fix at all."""

    exit_code = 3


class SourceError(FglocError):
    """An input source (a serial port, a network bridge) cannot be opened or closed on us."""

    exit_code = 4


class OutputError(FglocError):
    """An output folder or file cannot be created or written."""

    exit_code = 5


class Interrupted(FglocError):  # noqa: N818 (a stop on request, not a fault)
    """The run was stopped by a signal (Ctrl-C, SIGTERM) after its outputs were flushed."""

    def __init__(self, message: str, signum: int = 2) -> None:
        super().__init__(message)
        self.exit_code = 128 + signum


class ConfigError(FglocError):
    """A configuration file or option is invalid."""

    exit_code = 2


class VisualiserError(FglocError):
    """The viewer could not be started or reached."""


class WorkerError(FglocError):
    """A worker process that runs part of the estimator failed or died; the run stops with
    what it wrote so far."""

    exit_code = 6


class RendererError(VisualiserError):
    """No picture can be rendered here: the headless viewer did not start (no Vulkan
    driver: Debian's mesa-vulkan-drivers gives a software one) or did not answer."""

    exit_code = 7


class UnsafeOutputError(FglocError):
    """A run would replace or remove a file fgloc did not write (or one of its own inputs):
    it refuses before touching anything, naming the path."""

    exit_code = 2


class FolderInUseError(UnsafeOutputError):
    """Another fgloc run holds the output folder."""
