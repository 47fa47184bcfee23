"""Where qad keeps derived files, how a data root is resolved, and how files are written safely."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import stat
import sys
from pathlib import Path


def cache_dir() -> Path:
    """qad's cache directory: $QAD_CACHE, else ~/.cache/qad. Created on demand."""
    root = Path(os.environ.get("QAD_CACHE", Path.home() / ".cache" / "qad")).expanduser()
    root.mkdir(parents=True, exist_ok=True)
    return root


def root_key(data_root: str | os.PathLike) -> str:
    """A short stable key for a data root (its resolved path), for per-root cache folders."""
    resolved = str(Path(data_root).resolve())
    digest = hashlib.sha1(resolved.encode()).hexdigest()[:10]
    return f"{Path(resolved).name}-{digest}"


def root_cache(data_root: str | os.PathLike) -> Path:
    """The cache folder of one data root (graph distances, built features)."""
    path = cache_dir() / "roots" / root_key(data_root)
    path.mkdir(parents=True, exist_ok=True)
    return path


def file_sha256(path: str | os.PathLike) -> str:
    """The sha256 of a file's bytes (hex), read in blocks: the one digest of checkpoints, shipped weights and the
    input files a run records."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write a file so that readers never see a partial one: a temporary file beside it, renamed over it. On any
    error (a directory in the way, a name too long, a full disk, an interrupt) the temporary file is removed and the
    old file, if any, is left as it was; an OS error becomes a one-line ``OutputError`` naming ``path``."""
    from .errors import OutputError

    path = Path(path)
    if path.is_dir():
        raise OutputError(path, "is a directory, not a file")
    if path.exists() and not path.is_file():  # a device or a pipe (/dev/null, /dev/stdout): written to, not replaced
        try:
            with open(path, "wb") as fh:
                fh.write(data)
        except OSError as exc:
            raise OutputError(path, exc.strerror or str(exc), exc.errno) from None
        return
    if path.is_symlink():  # the link stays (/dev/stdout into a file, a link of the user's): its target is replaced
        path = path.resolve()
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    if len(os.fsencode(tmp.name)) > 255:  # a long final name is refused by the OS itself, in its own words
        tmp = path.with_name(f".qad-tmp{os.getpid()}-{hashlib.sha1(os.fsencode(path.name)).hexdigest()[:12]}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, OSError):
            raise OutputError(path, exc.strerror or str(exc), exc.errno) from None
        raise


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` runs on this machine (one of another user's counts as running)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True
    return True


def remove_dead_temporaries(path: str | os.PathLike, marker: str = "tmp") -> list[Path]:
    """Remove the temporaries ``.NAME.<marker>PID`` beside ``path`` that a killed process left (SIGKILL runs no
    cleanup): only those whose PID no longer runs, this process's own included; a live one's is left alone.
    Returns what was removed."""
    path = Path(path)
    prefix = f".{path.name}.{marker}"
    removed: list[Path] = []
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        tail = entry.name[len(prefix) :] if entry.name.startswith(prefix) else ""
        if not tail.isdigit() or tail.startswith("0") or entry.is_symlink():
            continue
        pid = int(tail)
        if pid != os.getpid() and pid_alive(pid):
            continue
        with contextlib.suppress(OSError):
            if entry.is_dir():
                shutil.rmtree(entry)
            else:
                entry.unlink()
            removed.append(entry)
    return removed


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def link_or_copy(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Hard-link ``src`` to ``dst`` (no extra disk), copying where links are not possible."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _json_int(text: str) -> int | float:
    """A JSON integer; one too large for any float (a damaged or hostile file) is read as an infinity, which every
    reader's finiteness check names, instead of failing a float conversion later (or Python's digit limit)."""
    value = int(text) if len(text) <= 310 else None  # a sign and 309 digits at most: no float holds a longer one
    if value is not None and abs(value) <= sys.float_info.max:
        return value
    return float("-inf") if text.startswith("-") else float("inf")


class DuplicateKeyError(json.JSONDecodeError):
    """An object of the JSON gives one key twice: ``json.loads`` keeps the last silently (a config edited at its
    first ``hidden_size`` trained with the second). A JSONDecodeError, so every reader names its file."""

    def __init__(self, key: str):
        super().__init__(f"the key {key!r} appears twice in one object (which value is meant?)", "", 0)
        self.key = key

    def __str__(self) -> str:
        return self.msg


def _unique_keys(pairs: list) -> dict:
    data = dict(pairs)
    if len(data) != len(pairs):
        seen: set = set()
        for key, _ in pairs:
            if key in seen:
                raise DuplicateKeyError(key)
            seen.add(key)
    return data


def loads_json(text: str):
    """``json.loads`` as qad's readers use it: integers beyond a float's range read as infinities; a key given
    twice in one object refused (``DuplicateKeyError``), never the last one kept silently."""
    return json.loads(text, parse_int=_json_int, object_pairs_hook=_unique_keys)


WEIGHTS_MANIFEST = "MANIFEST.json"  # shipped weights' record: its "files" map <checkpoint>/<file> to their sha256


def read_input_text(path: str | os.PathLike) -> str:
    """The text of the input file ``path`` (UTF-8, a byte-order mark read past); a character or block device
    (``/dev/zero``, ``/dev/urandom``, a disk) is refused as a DataError before it is read: it has no end, and was
    read until memory ran out. OSError and UnicodeDecodeError as ``Path.read_text`` raises them."""
    from .errors import DataError

    path = Path(path)
    with contextlib.suppress(OSError):  # a missing file: the read itself names it
        if stat.S_ISCHR(path.stat().st_mode) or stat.S_ISBLK(path.stat().st_mode):
            raise DataError(path, "is a device, not a file: name the file to read")
    return path.read_text(encoding="utf-8-sig")


def read_json(path: str | os.PathLike, missing: str = "file not found"):
    """The JSON in ``path``; any failure to read it is a one-line DataError naming the file (``missing`` when it
    does not exist): unreadable, not UTF-8, malformed, or nested too deeply to parse. A UTF-8 byte-order mark is
    read past."""
    from .errors import DataError

    path = Path(path)
    try:
        return loads_json(read_input_text(path))  # a byte-order mark (Windows editors) is skipped
    except FileNotFoundError:
        raise DataError(path, missing) from None
    except IsADirectoryError:
        raise DataError(path, "is a directory, not a JSON file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(path, f"cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise DataError(path, f"malformed JSON: {exc}") from None
    except RecursionError:
        raise DataError(path, "JSON nested too deeply to read") from None
