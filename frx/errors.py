"""Failures a user can act on. The CLI prints each as one line (`frx: error: ...`), no traceback
unless --debug; this module imports nothing heavy so that the CLI can catch them cheaply."""

from __future__ import annotations

from pathlib import Path


class CorruptCheckpoint(ValueError):
    """A checkpoint exists but cannot be read back whole (truncated, or of another structure)."""

    def __init__(self, path: Path, why: str):
        super().__init__(f"checkpoint {path} is corrupt or incomplete; re-make it with the stage "
                         "that made it")
        self.path, self.why = path, why  # the reader's own error: shown with --debug


class TrainingDiverged(RuntimeError):
    """Training produced a non-finite loss or parameters; nothing of that iteration was saved."""


class DeviceSplit(ValueError):
    """An env batch that does not divide evenly over the devices."""


class Refused(ValueError):
    """A request refused before any work (a missing, unfinished or damaged input; a phase the
    stage has no meaning for): the message says what to run instead."""


class Stopped(RuntimeError):
    """A stop request (SIGTERM: a time limit's `timeout`, a scheduler taking the machine back)
    honoured at a safe point, after the stage saved what it had: re-running it resumes there."""

    exit_code = 143  # 128 + SIGTERM, what a shell reports for a process the signal ended
