"""The ``qad`` command line: one entry point, subcommands registered from ``qad.commands``.

Exit codes: 0 success, 2 bad arguments or bad data (a one-line message), 1 a fault met while working
(``RunFault``, also one line) or anything unforeseen. Output closed early (``qad evaluate ... | head``) ends quietly
with 0.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import re
import sys

from .errors import QadError, Terminated, bounded

# Flags that name a file or folder: by metavar (DIR, FILE, JSON, RUN_DIR...) or by name where the metavar says none.
_PATH_METAVAR = re.compile(r"DIR|FILE|JSON|RUN|PATH")
_PATH_FLAGS = {"out", "data_root", "run", "teacher", "pretrain_teacher", "view_features", "object_features", "weights"}


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit 2, as argparse does, but without the usage dump
        self.exit(2, f"qad: error: {one_line(message)} (see `{self.prog} --help`)\n")

    def parse_known_args(self, args=None, namespace=None):
        """argparse's, then an empty name for a file or folder refused (``--out ""``: an unset shell variable;
        before, read as ``.``, or as no --out at all, so nothing was written and the exit was 0)."""
        namespace, rest = super().parse_known_args(args, namespace)
        for action in self._actions:
            value = getattr(namespace, action.dest, None)
            values = value if isinstance(value, (list, tuple)) else [value]
            if any(isinstance(v, str) and "\x00" in v for v in values):  # from Python (main([...])), never a shell
                flag = action.option_strings[0] if action.option_strings else action.dest
                self.error(f"argument {flag}: {value!r} holds a NUL byte (\\x00), which no command line can pass")
            names = isinstance(action.metavar, str) and _PATH_METAVAR.search(action.metavar)
            if not action.option_strings or not (names or action.dest in _PATH_FLAGS):
                continue
            value = getattr(namespace, action.dest, None)
            if value == "" or (isinstance(value, list) and "" in value):
                self.error(
                    f"argument {action.option_strings[0]}: an empty name (an unset variable?): name the file or folder"
                )
        return namespace, rest


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="qad", description="qad: train, distil, evaluate and deploy VLN agents (Query, Align, and Distill)."
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"qad {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    from . import commands

    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        if hasattr(module, "register"):
            module.register(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # what was typed: which flags were given at all
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        return _closed_pipe()
    except QadError as exc:
        print(f"qad: error: {one_line(str(exc))}", file=sys.stderr)
        return exc.exit_code
    except Terminated:
        print("qad: terminated (SIGTERM)", file=sys.stderr)
        return 143
    except ValueError as exc:  # a NUL byte in a name read from a record (a JSON "\\u0000"): the OS takes none
        if "null byte" not in str(exc) and "null character" not in str(exc):
            raise
        print(
            f"qad: error: a file or folder name read holds a NUL byte (\\x00), which no name can: {exc}",
            file=sys.stderr,
        )
        return 2
    except (OSError, ModuleNotFoundError, MemoryError, RuntimeError) as exc:  # what no qad check names: one line
        if isinstance(exc, RuntimeError) and not MACHINE_LIMITS.search(str(exc)):
            raise
        message, code = environment_error(exc)
        print(f"qad: error: {one_line(message)}", file=sys.stderr)
        return code
    except KeyboardInterrupt:
        print("qad: interrupted", file=sys.stderr)
        return 130


def one_line(message: str) -> str:
    """``message`` as one line: a newline or other control character in a name it quotes (an ``--out`` typed with
    one) is shown escaped, as Python writes it in a string (``\\n``), never as a second line; a value of megabytes
    it quotes is shortened (``errors.bounded``)."""
    return bounded("".join(c if c.isprintable() else repr(c)[1:-1] for c in message))


# RuntimeErrors of the machine, not of qad: a link loop (Python < 3.13; 3.13 raises an OSError), an allocation that
# does not fit (torch's allocators)
MACHINE_LIMITS = re.compile(r"^Symlink loop|can't allocate memory|out of memory")

# optional packages and the extra of pyproject.toml that brings them
EXTRAS = {"onnx": "export", "onnxruntime": "export", "onnxscript": "export"}


def environment_error(exc: BaseException) -> tuple[str, int]:
    """The one line and exit code of an error of the machine rather than of qad's input: a file the OS refuses
    (named, with the OS's reason: exit 2; a full disk or quota: exit 1, a fault met while working), a link loop
    (exit 2), memory that an allocation does not find (exit 1) or an optional package that is not installed (exit
    2, with the command that installs it)."""
    import errno

    if isinstance(exc, ModuleNotFoundError):
        name = (exc.name or "?").split(".")[0]
        extra = EXTRAS.get(name)
        hint = f"pip install 'qad[{extra}]'" if extra else f"pip install {name}"
        return f"this needs the Python package {name}, which is not installed ({hint})", 2
    if isinstance(exc, (MemoryError, RuntimeError)):
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if first.startswith("Symlink loop"):
            return f"{first} (a link that leads back to itself)", 2
        return f"not enough memory: {first}", 1  # a fault met while working, like a full disk
    assert isinstance(exc, OSError)
    where = " -> ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None)
    reason = exc.strerror or str(exc) or type(exc).__name__
    code = 1 if exc.errno in (errno.ENOSPC, errno.EDQUOT) else 2
    return (f"{where}: {reason}" if where else reason), code


def _closed_pipe() -> int:
    """The reader of stdout went away (``| head``): nothing more to say, and no traceback at exit."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except OSError:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
