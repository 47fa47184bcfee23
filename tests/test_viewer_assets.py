"""The episode viewer's script and style sheet as package data (``qad/viz/assets``): the page they make, the wheel
that carries them, their syntax."""

from __future__ import annotations

import hashlib
import shutil
import subprocess
from fnmatch import fnmatch
from pathlib import Path

import pytest
import tomllib

from qad.viz.episode import episode_html

ASSETS = Path(__file__).resolve().parents[1] / "src" / "qad" / "viz" / "assets"

# A record as episode_record writes it, small enough to read: 3 viewpoints on one floor, one step. The title carries
# what the page must escape (HTML in the title, ``</script>`` inside the inline JSON).
RECORD = {
    "version": 1,
    "title": "r2r val_unseen 5_0 <b>&</b> (scan scanB)",
    "dataset": "r2r",
    "instr_id": "5_0",
    "scan": "scanB",
    "instruction": "Walk to the door </script><!-- and stop.",
    "tokens": ["walk", "to", "the", "door"],
    "models": ["teacher"],
    "graph": {"viewpoints": ["b0", "b1", "b2"], "xy": [[0.0, 0.0], [1.0, 0.0], [1.0, 1.5]], "floor": [0, 0, 0],
              "edges": [[0, 1], [1, 2]]},
    "start": 0,
    "reference": [0, 1],
    "goals": [1],
    "trajectory": [0, 1],
    "stop": 1,
    "steps": [{"step": 0, "position": 0, "visited": [0], "frontier": [1], "route": [0], "action": 1,
               "action_label": "b1", "stop_p": 0.25,
               "candidates": [{"node": None, "label": "STOP", "fused": -1.0, "global": -1.0, "local": 0.5,
                               "fused_p": 0.25, "global_p": 0.3, "local_p": 0.4},
                              {"node": 1, "label": "b1", "fused": 0.1, "global": None, "local": 0.9,
                               "fused_p": 0.75, "global_p": None, "local_p": 0.6}],
               "text_attention": [0.4, 0.1, 0.2, 0.3]}],
}
TWO = {**RECORD, "models": ["teacher", "student"],
       "steps": [{**RECORD["steps"][0], "student": {"candidates": RECORD["steps"][0]["candidates"], "action": 1,
                                                     "text_attention": None},
                  "query_similarity": {"matrix": [[1.0, 0.5], [0.5, 1.0]], "teacher_local": 1, "student_local": 1}}]}

# sha256 of episode_html(RECORD) and episode_html(TWO) as written by the viewer when its script and style sheet were
# strings in qad/viz/episode.py (commit e1ddd06): moving them into files changed no byte of the page. Update these
# when the viewer is changed on purpose.
BEFORE = {
    "one": "f2f3371156e9b4d678bc714e2f69d0a3a074d7287416595b311022a5e993c9ba",
    "two": "9422464bee89f9188ab4897cacfce39b4bb9cf6d600bb8d74ccae1bfcfd1f4f0",
}


@pytest.mark.parametrize("name", ["one", "two"])
def test_page_is_byte_identical_to_the_inline_viewer(name):
    page = episode_html(RECORD if name == "one" else TWO)
    assert hashlib.sha256(page.encode()).hexdigest() == BEFORE[name]


def test_page_inlines_the_asset_files_verbatim():
    page = episode_html(TWO)
    script, style = (ASSETS / "episode.js").read_text(), (ASSETS / "episode.css").read_text()
    assert f"<script>\n{script}</script>" in page and f"<style>\n{style}</style>" in page
    assert "</script><!--" not in page.split('id="qad-record">')[1].split("</script>")[0]   # the JSON is escaped
    assert "<title>r2r val_unseen 5_0 &lt;b&gt;&amp;&lt;/b&gt; (scan scanB)</title>" in page
    assert '<svg id="student-scores"' in page and '<svg id="student-scores"' not in episode_html(RECORD)


def test_the_wheel_carries_the_assets():
    """pyproject's package-data globs name both files (setuptools puts a file in the wheel only then)."""
    config = tomllib.loads((ASSETS.parents[3] / "pyproject.toml").read_text())
    globs = config["tool"]["setuptools"]["package-data"]["qad"]
    for asset in ("episode.js", "episode.css"):
        assert (ASSETS / asset).is_file()
        assert any(fnmatch(f"viz/assets/{asset}", g) for g in globs), asset


@pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed: no syntax check of the script")
def test_the_script_parses():
    done = subprocess.run(["node", "--check", str(ASSETS / "episode.js")], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
