"""What ``qad demo`` prints: a line as each stage starts (with an estimate) and ends (with its time), "reused"
for the stages a second run reuses, and a closing summary naming files that exist."""

import re
from pathlib import Path

import pytest

from qad.demo import STAGES


def _stage_lines(text: str) -> list[tuple[int, str, str]]:
    return [(int(m[1]), m[2], m[3]) for m in re.finditer(r"^\[(\d)/6\] (\w+): (.*)$", text, re.M)]


@pytest.mark.slow
def test_demo_prints_its_stages_estimates_times_and_what_to_open(tiny_root, tmp_path, capsys):
    from qad.cli import main

    out = tmp_path / "demo"
    argv = ["demo", "--data-root", str(tiny_root), "--iters", "2", "--distill-iters", "2", "--out", str(out),
            "--no-progress"]
    assert main(argv) == 0
    first = capsys.readouterr()
    lines = _stage_lines(first.out)
    assert [name for _, name, _ in lines] == ["world"] + [s for s in STAGES[1:] for _ in (0, 1)]
    assert [i for i, _, _ in lines] == [1] + [i for i in range(2, 7) for _ in (0, 1)]
    assert lines[0][2].endswith("given (0 s)")
    for (_, name, begun), (_, same, ended) in zip(lines[1::2], lines[2::2]):
        assert name == same
        assert re.search(r"\(about \d+ (s|min)\b", begun), begun            # an estimate as it starts
        assert re.fullmatch(r"done in \d+ (s|min \d+ s|min)", ended), ended   # its time as it ends
    assert "training teacher-small for 2 iterations" in lines[1][2]
    assert "1 + 2 iterations" in lines[3][2]
    assert "9 episodes" in lines[5][2]
    assert "\r" not in first.err                                   # --no-progress: no bar
    summary = first.out[first.out.index("[demo] done in"):]
    named = [Path(p) for p in re.findall(r"(?<!\S)(/\S+)", summary)]
    assert {p.name for p in named} >= {"report.html", "results.json", "teacher", "student"}
    assert any(p.parent.name == "episodes" and p.suffix == ".html" for p in named)
    assert all(p.exists() for p in named), [p for p in named if not p.exists()]
    assert "report.md" in summary and (out / "report.md").exists()
    sr = re.search(r"SR: teacher ([\d.]+), student ([\d.]+), random ([\d.]+)", summary)
    import json

    results = json.loads((out / "results.json").read_text())
    assert [float(x) for x in sr.groups()] == [round(results["results"][k]["sr"], 1)
                                               for k in ("teacher", "student", "random")]
    models = results["models"]
    share = re.search(r"student: (\d+)% of the teacher's parameters, ([\d.]+)x", summary)
    assert int(share[1]) == round(100 * models["student"]["params"] / models["teacher"]["params"])
    assert float(share[2]) == round(models["student"]["steps_per_s"] / models["teacher"]["steps_per_s"], 1)

    assert main(argv) == 0                                         # the second run reuses both runs
    lines = _stage_lines(capsys.readouterr().out)
    assert [(name, text) for _, name, text in lines[:3]] == [
        ("world", lines[0][2]), ("teacher", "reused (0 s)"), ("student", "reused (0 s)")]
    assert [name for _, name, _ in lines[3:]] == [s for s in STAGES[3:] for _ in (0, 1)]
