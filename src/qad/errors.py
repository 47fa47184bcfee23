"""Errors that name the file and the record at fault."""

from __future__ import annotations


class QadError(Exception):
    """Base class of qad's user-facing errors (exit code 2 on the command line)."""


class DataError(QadError):
    """Bad input data: names the file and, where known, the record."""

    def __init__(self, path, message: str, record: str | None = None):
        self.path = str(path)
        self.record = record
        where = self.path if record is None else f"{self.path} [{record}]"
        super().__init__(f"{where}: {message}")


class ConfigError(QadError):
    """A bad configuration, preset name or command-line combination."""
