"""Errors that name the file and the record at fault.

On the command line every ``QadError`` is one line on stderr; its ``exit_code`` is 2 for bad input (data,
configuration, flags) and 1 for a fault met while working (``RunFault``: a diverged run, a busy run directory).
"""

from __future__ import annotations


class QadError(Exception):
    """Base class of qad's user-facing errors (exit code 2 on the command line)."""

    exit_code = 2


class DataError(QadError):
    """Bad input data: names the file and, where known, the record."""

    def __init__(self, path, message: str, record: str | None = None):
        self.path = str(path)
        self.record = record
        where = self.path if record is None else f"{self.path} [{shown(record)}]"
        super().__init__(f"{where}: {message}")


def shown(text, limit: int = 200) -> str:
    """``text`` as an error line quotes it: at most ``limit`` characters, the rest counted (a 10-MB instr_id in a
    predictions file was echoed whole, a 10-MB "one line")."""
    text = str(text)
    return text if len(text) <= limit else f"{text[: limit - 40]}... ({len(text)} characters)"


# no path the OS takes is longer (PATH_MAX 4096): a longer word in an error line is a value quoted from a record
WORD_LIMIT = 4200
LINE_LIMIT = 10_000


def bounded(message: str) -> str:
    """``message`` as the error line prints it: a word (no blank in it) longer than any path shortened as ``shown``
    does, and a line still longer than ``LINE_LIMIT`` cut in its middle, the characters left out counted (before, a
    1-MB viewpoint id, a heading of a million numbers or a 1-MB unknown config key was quoted whole: one
    "line" of megabytes)."""
    if len(message) <= LINE_LIMIT:
        return message
    words = message.split(" ")
    message = " ".join(shown(w) if len(w) > WORD_LIMIT else w for w in words)
    if len(message) <= LINE_LIMIT:
        return message
    head, tail = LINE_LIMIT * 6 // 10, LINE_LIMIT // 5
    return f"{message[:head]} ... ({len(message) - head - tail} characters left out) ... {message[-tail:]}"


class ConfigError(QadError):
    """A bad configuration, preset name or command-line combination."""


class OutputError(QadError):
    """A file qad cannot write (a directory in its place, a name too long, no permission, a full disk): names the
    file. Exit code 2, or 1 when the disk or quota is full (a fault met while working, not bad input)."""

    def __init__(self, path, message: str, errno: int | None = None):
        import errno as codes

        self.path = str(path)
        if errno in (codes.ENOSPC, codes.EDQUOT):
            self.exit_code = 1
        super().__init__(f"cannot write {self.path}: {message}")


class RunFault(QadError):
    """A fault met while working (a run that diverged, a run directory held by another process): exit code 1."""

    exit_code = 1


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the process is, so that it unwinds like Ctrl-C (cleanup, lock released); the command
    line exits 143 (128 + SIGTERM) instead of Ctrl-C's 130."""
