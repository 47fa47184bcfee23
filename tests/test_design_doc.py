"""docs/design.md against the code: every signature it quotes names an object that exists, with those parameters.

The convention (docs/design.md says it too): an inline code span that starts with a name and a parenthesis,
`name(args)` or `dotted.name(args)`, quotes a signature. The name is looked up, in this order,
1. under the package its section's heading names (`## Data layer (`qad.data`)`; a `###` section keeps its
   parent's), then under `qad`, then as written when it starts with `qad.`;
2. a bare name, as an attribute of a class an earlier signature of the same paragraph or list item quoted (a
   class called, or a class after `->`): `NavEnv(...)` then `step(targets)` is `NavEnv.step`;
3. in the modules of the section's package, where exactly one object of that name must be found.
Each argument's first word is a parameter name (`txt_ids [B,L]`, `strict=True`, `**fields`); `...` stands for
parameters left out and a lone `*` for the start of the keyword-only ones. The names must be parameters of the
object, in the signature's order; those after a `*` keyword-only, those before it not. `Class(args).method(args)`
checks both calls, and a `-> Class(fields)` return is checked like a call.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import re
from pathlib import Path

import pytest

DESIGN = Path(__file__).resolve().parents[1] / "docs" / "design.md"
NAME = r"[A-Za-z_][\w.]*"
CALL = re.compile(rf"({NAME})\(")


def _close(text: str, start: int) -> int:
    """The index of the parenthesis that closes the one before ``start``."""
    depth = 1
    for i in range(start, len(text)):
        depth += {"(": 1, "[": 1, "{": 1, ")": -1, "]": -1, "}": -1}.get(text[i], 0)
        if depth == 0:
            return i
    raise ValueError(f"unbalanced parentheses in `{text}`")


def _split_args(args: str) -> list[str]:
    parts, depth, cur = [], 0, ""
    for ch in args:
        depth += {"(": 1, "[": 1, "{": 1, ")": -1, "]": -1, "}": -1}.get(ch, 0)
        if ch == "," and depth == 0:
            parts.append(cur.strip())
            cur = ""
        else:
            cur += ch
    return [p for p in [*parts, cur.strip()] if p]


def _calls(span: str) -> list[tuple[str, list[str], bool]]:
    """``(name, arguments, chained)`` for the span's leading call, a ``.method(...)`` chained to it and a
    ``-> Name(...)`` return; ``chained`` marks a call on the object of the one before it."""
    out = []
    m = CALL.match(span)
    end = _close(span, m.end())
    out.append((m[1], _split_args(span[m.end():end]), False))
    rest = span[end + 1:]
    chained = re.match(r"\.([A-Za-z_]\w*)\(", rest)
    if chained:
        close = _close(rest, chained.end())
        out.append((chained[1], _split_args(rest[chained.end():close]), True))
        rest = rest[close + 1:]
    returned = re.match(rf"\s*->\s*[\[(]?({NAME})\(", rest)
    if returned:
        out.append((returned[1], _split_args(rest[returned.end():_close(rest, returned.end())]), False))
    return out


def _blocks(text: str):
    """``(first line number, text)`` of each heading, paragraph and list item (a blank line, a heading or a line
    starting "- " begins a new one); fenced blocks (the layer diagram) left out."""
    block, first, fenced = [], 0, False
    for number, line in enumerate(text.splitlines(), 1):
        if line.startswith("```"):
            fenced = not fenced
            continue
        if fenced:
            continue
        if not line.strip() or line.startswith(("#", "- ")):
            if block:
                yield first, "\n".join(block)
            block, first = [], number
            if line.startswith("#"):
                yield number, line
                continue
            if not line.strip():
                continue
        if not block:
            first = number
        block.append(line)
    if block:
        yield first, "\n".join(block)


def quoted_signatures() -> list[tuple[int, str, str, list[str]]]:
    """``(line, section package, span, [the block's earlier spans])`` for every signature span of design.md."""
    found, package, parent = [], "qad", "qad"
    for line, chunk in _blocks(DESIGN.read_text()):
        heading = re.match(r"(#+) ", chunk)
        if heading:
            named = re.search(r"`(qad(?:\.\w+)*)`", chunk)
            if len(heading[1]) <= 2:
                parent = package = named[1] if named else "qad"
            else:
                package = named[1] if named else parent
            continue
        block: list[str] = []
        for span in re.finditer(r"`([^`]+)`", chunk):
            code = " ".join(span[1].split())
            if CALL.match(code):
                found.append((line + chunk.count("\n", 0, span.start()), package, code, list(block)))
            block.append(code)
    return found


def _walk(package: str):
    """The package and every module under it, by its files (``qad.data`` is a namespace package, which
    ``pkgutil.walk_packages`` does not enter); ``__main__`` (it runs the command line) left out."""
    mod = importlib.import_module(package)
    yield mod
    for folder in map(Path, getattr(mod, "__path__", [])):
        for file in sorted(folder.rglob("*.py")):
            parts = file.relative_to(folder).with_suffix("").parts
            if parts[-1] in ("__init__", "__main__"):
                parts = parts[:-1] if parts[-1] == "__init__" else ()
            if parts:
                try:
                    yield importlib.import_module(".".join((package, *parts)))
                except ImportError:  # an optional extra not installed
                    continue


def _lookup(base: str, dotted: str):
    """``base.dotted``, or None. A submodule of that name wins over a package's attribute (importing the submodule
    replaces the attribute, so the same name would mean one or the other by what was imported before); a module
    found stands for its namesake (`rollout` in qad.agent is ``qad.agent.rollout.rollout``) or is reported."""
    obj = importlib.import_module(base)
    for part in dotted.split("."):
        if inspect.ismodule(obj) and hasattr(obj, "__path__") and importlib.util.find_spec(f"{obj.__name__}.{part}"):
            obj = importlib.import_module(f"{obj.__name__}.{part}")
        else:
            obj = getattr(obj, part, None)
        if obj is None:
            return None
    if inspect.ismodule(obj):
        return getattr(obj, dotted.rsplit(".", 1)[-1], f"`{base}.{dotted}` is a module")
    return obj if callable(obj) else None


def resolve(name: str, package: str, classes: list[type]):
    """The object a quoted name stands for (see the module's docstring), or a message why there is none."""
    absolute = name.startswith("qad.")
    for base, dotted in [("qad", name[4:])] if absolute else [(package, name), ("qad", name)]:
        obj = _lookup(base, dotted)
        if obj is not None:
            return obj
    if "." not in name:
        for cls in reversed(classes):
            if callable(getattr(cls, name, None)):
                return getattr(cls, name)
    hits = {}
    for mod in _walk(package):
        obj = _lookup(mod.__name__, name)
        if obj is not None and not isinstance(obj, str):
            hits[id(obj)] = (mod.__name__, obj)
    if len(hits) == 1:
        return next(iter(hits.values()))[1]
    where = sorted(m for m, _ in hits.values())
    return f"`{name}` is {'in ' + ', '.join(where) + ': ambiguous' if where else 'not found'} under {package}"


def check_parameters(obj, args: list[str]) -> str | None:
    """None where the quoted arguments are parameters of ``obj`` in its order, else what is wrong."""
    params = list(inspect.signature(obj).parameters.values())
    if params and params[0].name == "self":
        params = params[1:]
    names = [p.name for p in params]
    pos, keyword_only = 0, False
    for arg in args:
        if arg in ("...", "/"):
            continue
        if arg == "*":
            keyword_only = True
            continue
        m = re.match(r"\*{0,2}([A-Za-z_]\w*)", arg)
        if not m:
            return f"`{arg}` is not a parameter name"
        if m[1] not in names[pos:]:
            where = "not a parameter" if m[1] not in names else "out of order"
            return f"`{m[1]}` is {where}: the parameters are ({', '.join(names)})"
        pos = names.index(m[1], pos) + 1
        kind = params[pos - 1].kind
        if keyword_only and kind is not inspect.Parameter.KEYWORD_ONLY:
            return f"`{m[1]}` is quoted after `*` but is not keyword-only"
        if "*" in args and not keyword_only and kind is inspect.Parameter.KEYWORD_ONLY:
            return f"`{m[1]}` is keyword-only but is quoted before `*`"
    return None


SIGNATURES = quoted_signatures()


def test_design_doc_quotes_signatures():
    # the convention is in use: the doc's run/distill/plan signatures among them
    assert len(SIGNATURES) >= 40
    assert any(code.startswith("run(plan, *") for _, _, code, _ in SIGNATURES)


@pytest.mark.parametrize("line, package, code, block", SIGNATURES, ids=[f"L{s[0]}:{s[2][:40]}" for s in SIGNATURES])
def test_a_quoted_signature_matches_the_code(line, package, code, block):
    classes = []
    for earlier in block:  # the classes the paragraph quoted before this span, in order
        if CALL.match(earlier):
            for name, _, chained in _calls(earlier):
                obj = None if chained else resolve(name, package, classes)
                if inspect.isclass(obj):
                    classes.append(obj)
        returned = re.fullmatch(r"(?:.*->\s*)?\[?([A-Z]\w*)\]?", earlier)  # `Name`, `... -> ScanGraph`
        if returned:
            obj = resolve(returned[1], package, classes)
            if inspect.isclass(obj):
                classes.append(obj)
    previous = None
    for name, args, chained in _calls(code):
        if chained:
            assert inspect.isclass(previous), f"design.md:{line} `{code}`: `.{name}` chained to a non-class"
            obj = getattr(previous, name, None)
            assert callable(obj), f"design.md:{line} `{code}`: {previous.__name__} has no `{name}`"
        else:
            obj = resolve(name, package, classes)
            assert not isinstance(obj, str), f"design.md:{line} `{code}`: {obj}"
        problem = check_parameters(obj, args)
        assert problem is None, f"design.md:{line} `{code}`: {getattr(obj, '__qualname__', name)}: {problem}"
        if inspect.isclass(obj):
            classes.append(obj)
        previous = obj


def test_the_checker_reads_the_convention():
    # a keyword-only parameter quoted before `*`, a name out of order, an argument that is no name
    def f(a, b, *, c, **rest):
        pass

    assert check_parameters(f, ["a", "*", "c"]) is None
    assert check_parameters(f, ["a [B,L]", "b=1", "...", "**rest"]) is None
    assert "keyword-only" in check_parameters(f, ["a", "c", "*"])
    assert "out of order" in check_parameters(f, ["b", "a"])
    assert "not a parameter" in check_parameters(f, ["d"])
    assert "not a parameter name" in check_parameters(f, ["[Section]"])
    assert _calls("X(a, [B,L]).get(s) -> Y(p, q)") == [("X", ["a", "[B,L]"], False), ("get", ["s"], True),
                                                       ("Y", ["p", "q"], False)]
