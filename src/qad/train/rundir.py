"""What a run directory needs before any work starts: a writable place, one owner (``<out>/.lock``), and SIGTERM
handled like SIGINT so that an interrupted run ends through the same cleanup (and resumes exactly).

The lock file holds ``{"pid", "host", "started"}``; it is created with ``O_CREAT | O_EXCL`` (one winner), removed
at exit (also on an exception or a signal turned into one), and taken over, with a note on stderr, when it was left
by a process of this host that no longer runs. A lock of another host is never taken over: remove it by hand.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path

from ..errors import ConfigError, RunFault, Terminated
from ..paths import WEIGHTS_MANIFEST

LOCK_NAME = ".lock"


def _probe(folder: Path, flag: str, what: Path) -> None:
    probe = folder / f".qad-write-probe.{os.getpid()}"
    try:
        with open(probe, "wb") as fh:
            fh.write(b"x")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"{flag} {what}: not writable ({exc.strerror or exc})") from None


def check_out_dir(path: str | os.PathLike, flag: str = "--out") -> Path:
    """Create the output directory ``path`` if needed and check that files can be written there (ConfigError)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{flag} {path}: is a file, not a directory")
    check_not_in_checkpoints(path, flag)  # a run folder in RUN/best/ went with best/ at the run's next save
    if path.is_symlink() and not path.exists():  # before, "cannot create the directory (File exists)"
        raise ConfigError(
            f"{flag} {path}: a link to {os.readlink(path)}, which does not exist: make it, or name another"
        )
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{flag} {path}: cannot create the directory ({exc.strerror or exc})") from None
    _probe(path, flag, path)
    return path


def check_out_file(path: str | os.PathLike, flag: str = "--out") -> Path:
    """Check that the output file ``path`` can be written (its folder is created if needed; ConfigError)."""
    if str(path).endswith(("/", os.sep)):  # Path() drops the slash: DIR/ would be written as a file DIR
        raise ConfigError(f"{flag} {path}: names a folder (it ends with /); name the file to write")
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{flag} {path}: is a directory, not a file")
    if path.exists() and not path.is_file():  # a device or a pipe (/dev/null): written to, not replaced
        if not os.access(path, os.W_OK):
            raise ConfigError(f"{flag} {path}: not writable")
        return path
    check_not_a_record(path, flag)
    parent = path.parent
    if parent.exists() and not parent.is_dir():
        raise ConfigError(f"{flag} {path}: {parent} is a file, not a directory")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{flag} {path}: cannot create {parent} ({exc.strerror or exc})") from None
    if path.exists() and not os.access(path, os.W_OK):
        raise ConfigError(f"{flag} {path}: not writable")
    try:
        longest = os.pathconf(parent, "PC_NAME_MAX")
    except (OSError, ValueError):
        longest = 255
    if len(os.fsencode(path.name)) > longest:
        raise ConfigError(f"{flag} {path}: the file name is longer than this file system allows ({longest} bytes)")
    _probe(parent, flag, path)
    return path


IGNORED = (LOCK_NAME, ".qad-write-probe")  # what a folder may hold and still count as empty


def _json_keys(path: Path) -> set:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return set()
    return set(data) if isinstance(data, dict) else set()


def _json_field(path: Path, key: str):
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return None
    return data.get(key) if isinstance(data, dict) else None


def output_kind(folder: str | os.PathLike) -> str | None:
    """The kind of qad output ``folder`` holds, read from its records (older folders too): ``distill``
    (teachers.json), ``demo`` (its results.json, its ``demo-teacher`` run or its undistilled student's
    predictions), ``weights`` (shipped weights: a MANIFEST.json of their files), ``export`` (onnx_export.json),
    ``train`` (train_config.json, a ``last``/``best`` checkpoint, or a run.json naming its stage), None for none of
    these (a user's folder that merely holds an entry named ``best``, or their own run named ``teacher``)."""
    folder = Path(folder)
    if (folder / "teachers.json").is_file() or (folder / "distill_config.json").is_file():
        return "distill"
    if (
        {"targets", "made"} <= _json_keys(folder / "results.json")
        or (folder / "preds" / "student-alone.json").is_file()
        or _json_field(folder / "teacher" / "run.json", "config") == "demo-teacher"
    ):
        return "demo"
    if "files" in _json_keys(folder / WEIGHTS_MANIFEST):
        return "weights"
    if (folder / "onnx_export.json").is_file():
        return "export"
    if (folder / "train_config.json").is_file() or any(_is_checkpoint(folder / name) for name in ("last", "best")):
        return "train"
    if "stage" in _json_keys(folder / "run.json"):
        return "train"
    return None


def _is_checkpoint(path: Path) -> bool:
    """``path`` (a run's ``last``/``best``) is a checkpoint: a folder with a checkpoint's files, or qad's link into
    the run's ``.ckpt/`` (dangling too: a damaged run is still a run); a user's file or folder of that name is not."""
    if path.is_symlink():
        return os.readlink(path).startswith(".ckpt")
    return path.is_dir() and any((path / name).is_file() for name in ("trainer_state.json", "model.safetensors"))


def same_path(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether ``a`` and ``b`` name one file or folder (links, ``..`` and hard links resolved)."""
    a, b = Path(a), Path(b)
    with contextlib.suppress(OSError):
        if a.exists() and b.exists() and os.path.samefile(a, b):
            return True
    return a.resolve() == b.resolve()


def check_not_input(out: str | os.PathLike, inputs=(), roots=(), flag: str = "--out") -> None:
    """Refuse (ConfigError) an output that is one of the command's ``inputs`` (the same file, links resolved), an
    existing file inside one of its input folders ``roots`` (a data root, a run), or a folder holding an input."""
    out = Path(out)
    for given in inputs:
        if given is not None and same_path(out, given):
            raise ConfigError(f"{flag} {out}: is an input of this command ({given}); choose another output")
    resolved = out.resolve()
    for root in roots:
        if root is None:
            continue
        root = Path(root).resolve()
        if resolved == root or (root in resolved.parents and out.exists()):
            raise ConfigError(f"{flag} {out}: lies in {root}, an input of this command; choose another output")
        if out.is_dir() and resolved in root.parents:
            raise ConfigError(f"{flag} {out}: holds {root}, an input of this command; choose another output")
    for given in inputs:
        if given is not None and out.is_dir() and resolved in Path(given).resolve().parents:
            raise ConfigError(f"{flag} {out}: holds {given}, an input of this command; choose another output")


def check_folder_not_input(out: str | os.PathLike, inputs=(), flag: str = "--out") -> None:
    """Refuse (ConfigError) an output folder that is one of the command's input folders ``inputs`` or lies in one
    (what the command writes there would land among what it reads)."""
    resolved = Path(out).resolve()
    for given in inputs:
        if given is None:
            continue
        folder = Path(given).resolve()
        if resolved == folder or folder in resolved.parents:
            where = "is" if resolved == folder else "lies in"
            raise ConfigError(f"{flag} {out}: {where} {given}, an input of this command; choose another folder")


# The records of a run folder a command reads beside its checkpoints (never an output of another command).
RUN_RECORDS = (
    "run.json",
    "train_config.json",
    "log.jsonl",
    "teachers.json",
    "distill_config.json",
    "distill_stages.json",
    "results.json",
)


def check_not_run_input(out: str | os.PathLike, runs=(), roots=(), flag: str = "--out") -> None:
    """``check_not_input`` for a command that reads runs (a run folder, or a checkpoint folder itself): ``out`` is
    none of their records, nor an existing file of their checkpoints, nor one of ``roots`` (a data root)."""
    inputs, folders = [], list(roots)
    for run in runs:
        if run is None:
            continue
        run = Path(run)
        inputs += [run / name for name in RUN_RECORDS]
        folders += [run / "best", run / "last"]
        if (run / "model.safetensors").exists():  # a checkpoint folder given directly
            folders.append(run)
    check_not_input(out, inputs=inputs, roots=folders, flag=flag)


def check_not_in_checkpoints(path: str | os.PathLike, flag: str = "--out") -> None:
    """Refuse (ConfigError) an output file or folder inside a run's checkpoints (``RUN/best/x``, ``RUN/.ckpt/...``,
    links resolved): qad replaces a checkpoint's folder whole at its next save, and what was written there with it;
    or inside shipped weights (``qad/demo_weights``, its checkpoint folders: what ``--teacher`` and ``--run`` read)."""
    real = Path(os.path.realpath(path))
    for parent in (real, *real.parents):
        if parent.name in ("best", "last") and output_kind(parent.parent) in ("train", "distill"):
            # a run without that checkpoint yet (a pretraining run has no best/): a folder made there is adopted
            # into .ckpt/ at the run's next start or save, then removed with what was written in it
            raise ConfigError(
                f"{flag} {path}: lies in {parent}, a checkpoint of the qad {output_kind(parent.parent)} output "
                f"{parent.parent}, replaced whole at its next save; choose another output"
            )
        if parent == real:
            continue
        if parent.name == ".ckpt" and output_kind(parent.parent) is not None:
            raise ConfigError(
                f"{flag} {path}: lies in {parent}, the checkpoints of the qad {output_kind(parent.parent)} output "
                f"{parent.parent}, each replaced whole at its next save; choose another output"
            )
        if output_kind(parent) == "weights":
            raise ConfigError(
                f"{flag} {path}: lies in {parent}, shipped weights (read, never written); choose another output"
            )
        if output_kind(parent) == "export":  # the next export into that place replaces the folder whole
            raise ConfigError(
                f"{flag} {path}: lies in {parent}, a qad ONNX export, replaced whole at its next export; "
                "choose another output"
            )


def check_not_a_record(path: str | os.PathLike, flag: str = "--out") -> None:
    """Refuse (ConfigError) an output file that would replace a record of a qad output folder (its ``run.json``,
    ``results.json``...) or a file of a checkpoint: another command's output is never written over."""
    path = Path(path)
    check_not_in_checkpoints(path, flag)
    lock_of = output_kind(path.parent) if path.name == LOCK_NAME else None
    if lock_of is not None:  # a file there is a lock to the next run (taken over and removed), a live run's lost
        raise ConfigError(
            f"{flag} {path}: is the lock of the qad {lock_of} output {path.parent}; choose another output"
        )
    if not path.is_file():
        return
    folder = path.parent
    kind = output_kind(folder) if path.name in RUN_RECORDS else None
    if kind is not None:
        raise ConfigError(f"{flag} {path}: is a record of the qad {kind} output {folder}; choose another output")
    if kind is None and output_kind(folder) == "demo":  # its report.html, report.md: every file at its top is its own
        raise ConfigError(f"{flag} {path}: is a file of the qad demo output {folder}; choose another output")
    if (folder / "trainer_state.json").is_file() or (folder / "model.safetensors").is_file():
        raise ConfigError(f"{flag} {path}: is a file of the checkpoint {folder}; choose another output")
    outer = output_kind(folder.parent) if folder.parent != folder else None
    if outer is not None:  # a run's validation predictions (RUN/preds/val_unseen.json), a demo's episodes...
        raise ConfigError(f"{flag} {path}: is a file of the qad {outer} output {folder.parent}; choose another output")


def check_out_kind(out: str | os.PathLike, kind: str, flag: str = "--out", layout=None) -> Path:
    """The output-folder rule, before any work: ``out`` is new, empty, or the ``kind`` command's own previous
    output; a run of another kind or a folder of the user's (anything else, not empty) is refused (ConfigError).
    ``layout`` (a command whose folder holds no record of its own, such as ``qad reproduce``): whether an entry's
    name is one that command writes; a folder of such entries only is its previous output, stopped or finished."""
    out = Path(out)
    if not out.is_dir():
        return out
    found = output_kind(out)
    if found is not None and found != kind:
        raise ConfigError(
            f"{flag} {out}: holds a qad {found} output, not a {kind} one; choose another folder (qad never "
            f"writes one kind of output over another)"
        )
    if found is None:
        try:
            entries = [e.name for e in out.iterdir() if not _empty(e)]
        except OSError as exc:
            raise ConfigError(f"{flag} {out}: cannot read the folder ({exc.strerror or exc})") from None
        if layout is not None and all(layout(name) for name in entries):
            return out
        if entries:
            raise ConfigError(
                f"{flag} {out}: is a folder that is not empty and not a qad {kind} output (it holds "
                f"{len(entries)} {'entry' if len(entries) == 1 else 'entries'}, e.g. {sorted(entries)[0]!r}); "
                "choose a new or empty folder"
            )
    return out


def check_out_place(out: str | os.PathLike, flag: str = "--out") -> Path:
    """Before any work, and without making it: an output folder ``out`` is not a file and can be made and written
    (``check_out_file``'s checks of its name and parent); ConfigError otherwise."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{flag} {out}: is a file, not a directory")
    if out.is_dir():
        check_not_in_checkpoints(out, flag)
        _probe(out, flag, out)
        return out
    return check_out_file(out, flag)


def check_out_folder(out: str | os.PathLike, kind: str, flag: str = "--out", layout=None) -> Path:
    """``check_out_place`` for the output folder of a ``kind`` command, after the output rule (``check_out_kind``:
    ``layout`` as there)."""
    check_out_kind(out, kind, flag, layout)
    return check_out_place(out, flag)


def _empty(entry: Path) -> bool:
    """A lock, a write probe, or a folder holding nothing but these (what a run stopped at its start leaves)."""
    if entry.name.startswith(IGNORED):
        return True
    return entry.is_dir() and not entry.is_symlink() and all(_empty(e) for e in entry.iterdir())


# The training options that say what a run trains (not those a run resolves or caps itself, such as the batch size
# at the split or amp_cpu): a run re-entered with others is refused (``same_record(..., only=TRAINED)``).
TRAINED = (
    "dataset",
    "iters",
    "lr",
    "optimizer",
    "weight_decay",
    "train_alg",
    "ml_weight",
    "seed",
    "blind",
    "train_splits",
    "val_splits",
    "max_steps",
    "distill_alpha",
    "distill_weight",
    "ntd_weighting",
    "ntd_branches",
    "distill_method",
    "use_ntd",
    "use_kl",
    "pretrain_tasks",
)


def same_record(path: str | os.PathLike, data, what: str, flag: str = "--out", ignore=(), only=None) -> None:
    """A finished or started run re-entered: its record ``path`` (JSON) must say what ``data`` says (``ignore``: keys
    a run may change itself; ``only``: compare these keys alone), else the run would be silently skipped or mixed
    with another's (ConfigError naming the keys that differ)."""
    path = Path(path)
    if not path.exists():
        return
    from ..paths import read_json

    saved = read_json(path)
    data = json.loads(json.dumps(data))  # as it would be recorded: tuples as lists
    if isinstance(saved, dict) and isinstance(data, dict):
        keep = (lambda k: k in only) if only is not None else (lambda k: k not in ignore)
        saved = {k: v for k, v in saved.items() if keep(k)}
        data = {k: v for k, v in data.items() if keep(k)}
    if saved == data:
        return
    if isinstance(saved, dict) and isinstance(data, dict):
        keys = sorted(k for k in saved.keys() | data.keys() if saved.get(k) != data.get(k))
    else:
        keys = ["(all)"]
    shown = ", ".join(keys[:6]) + (", ..." if len(keys) > 6 else "")
    raise ConfigError(
        f"{flag} {path.parent}: holds a {what} with other settings ({path.name} differs in {shown}); "
        f"choose another folder (or --resume it as it was)"
    )


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class RunLock:
    """``with RunLock(out):`` holds ``out/.lock`` for the block; RunFault when another live process holds it."""

    def __init__(self, out: str | os.PathLike):
        self.path = Path(out) / LOCK_NAME
        self.held = False

    def _create(self) -> bool:
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
        with os.fdopen(fd, "w") as fh:
            fh.write(json.dumps(info))
            fh.flush()
            os.fsync(fh.fileno())
        self.held = True
        return True

    def _read(self) -> dict | None:
        try:
            info = json.loads(self.path.read_text())
        except FileNotFoundError:
            return {}
        except (OSError, ValueError):
            return None
        return info if isinstance(info, dict) else None

    def acquire(self) -> "RunLock":
        for _ in range(3):
            if self._create():
                return self
            info = self._read()
            if info == {}:  # removed meanwhile: try again
                continue
            if info is None:  # being written just now, or garbage: a live writer needs a moment
                time.sleep(0.2)
                info = self._read()
                if info is None:
                    age = time.time() - self.path.stat().st_mtime
                    if age < 60:
                        raise RunFault(
                            f"{self.path.parent} is in use (unreadable lock file {self.path}, "
                            f"{age:.0f} s old; remove it if no run uses the directory)"
                        )
                    info = {"pid": None, "host": socket.gethostname()}
                elif info == {}:
                    continue
            pid, host = info.get("pid"), info.get("host")
            here = host == socket.gethostname()
            if here and isinstance(pid, int) and pid == os.getpid():
                raise RunFault(f"{self.path.parent} is already in use by this process (pid {pid})")
            if not here or (isinstance(pid, int) and _alive(pid)):
                raise RunFault(
                    f"{self.path.parent} is in use by pid {pid} on host {host} "
                    f"(since {info.get('started', '?')}; lock {self.path})"
                )
            # stale: this host, the process is gone. Move it aside, check it is the one judged, take over.
            aside = self.path.with_name(f"{LOCK_NAME}.stale{os.getpid()}")
            try:
                os.rename(self.path, aside)
            except FileNotFoundError:
                continue
            moved = None
            with contextlib.suppress(OSError, ValueError):
                moved = json.loads(aside.read_text())
            if isinstance(moved, dict) and moved.get("pid") not in (pid, None) and _alive(moved["pid"]):
                with contextlib.suppress(OSError):
                    os.link(aside, self.path)  # a live owner's fresh lock: put it back
                aside.unlink(missing_ok=True)
                continue
            aside.unlink(missing_ok=True)
            print(
                f"qad: note: {self.path}: took over a stale lock of pid {pid} on {host} (no longer running)",
                file=sys.stderr,
                flush=True,
            )
        if self._create():
            return self
        raise RunFault(f"{self.path.parent} is in use (could not take its lock {self.path})")

    def release(self) -> None:
        if not self.held:
            return
        self.held = False
        info = self._read()
        if isinstance(info, dict) and info.get("pid") == os.getpid() and info.get("host") == socket.gethostname():
            with contextlib.suppress(OSError):
                self.path.unlink()

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


@contextlib.contextmanager
def sigterm_as_interrupt():
    """Inside the block SIGTERM raises ``Terminated`` (a KeyboardInterrupt); the old handler comes back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Terminated(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def launch_rank() -> int:
    """This process's rank in a ``torchrun`` launch (0 outside one)."""
    try:
        return int(os.environ.get("RANK", "0"))
    except ValueError:
        return 0


@contextlib.contextmanager
def run_directory(out: str | os.PathLike, flag: str = "--out", kind: str | None = None):
    """Everything a run into ``out`` holds for its duration: the output-folder rule for a ``kind`` run
    (``check_out_kind``) and a writable ``out`` (checked first, exit 2), its lock (exit 1 when busy; taken by rank 0
    of a ``torchrun`` launch for all its processes), and SIGTERM turned into an interrupt."""
    if kind is not None:
        check_out_kind(out, kind, flag)
    created = not os.path.lexists(out)
    path = check_out_dir(out, flag)
    try:
        with sigterm_as_interrupt(), RunLock(path) if launch_rank() == 0 else contextlib.nullcontext():
            yield path
    except BaseException:
        if created and launch_rank() == 0:
            remove_if_empty(path)
        raise


def remove_if_empty(folder: Path) -> bool:
    """Remove ``folder`` when it holds nothing but empty folders, locks and write probes (what a run that failed
    before writing anything leaves): a refused run leaves no empty --out behind. Whether it was removed."""
    if not folder.is_dir() or folder.is_symlink() or not _empty(folder):
        return False
    for dirpath, _, filenames in os.walk(folder, topdown=False):
        for name in filenames:
            with contextlib.suppress(OSError):
                os.unlink(os.path.join(dirpath, name))
        with contextlib.suppress(OSError):
            os.rmdir(dirpath)
    return not folder.exists()
