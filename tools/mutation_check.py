"""Does the test net catch the one-line bugs it was written for? Each mutant is applied to a copy of ``src/`` (the
working tree is never touched), ``tests/test_net.py`` runs against the copy, and the mutant must make it fail.

Usage: .venv/bin/python tools/mutation_check.py   (from the repository root; about a minute)
Prints one line per mutant, CAUGHT or MISSED (the unchanged copy first: PASSES), and exits 1 if any was missed.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# (file, text, replacement, what the bug is); the first, no change at all, must pass
MUTANTS = [
    ("qad/models/parts.py", "", "", "control: the copy unchanged"),
    ("qad/train/stages.py", "cfg.distill_alpha * ntd * cfg.use_ntd + (1 - cfg.distill_alpha) * kl",
     "(1 - cfg.distill_alpha) * ntd * cfg.use_ntd + cfg.distill_alpha * kl", "alpha and 1 - alpha swapped in L_D"),
    ("qad/models/parts.py",
     "global_scores = global_scores * sigma  # [B,N]\n        local_scores = local_scores * (1 - sigma)",
     "global_scores = global_scores * (1 - sigma)  # [B,N]\n        local_scores = local_scores * sigma",
     "the fusion gate's sigma and 1 - sigma swapped"),
    ("qad/models/parts.py", "q_local, probs = layer(q_local, local_bias, local)",
     "q_local, probs = layer(q_local, key_bias(global_mask), glob)", "the NQG's local slots attend to global tokens"),
    ("qad/models/parts.py",
     "            slots, _ = self_layer(slots, self_bias=slot_bias)\n"
     "            slots, probs = text_layer(slots, txt_bias, txt_embeds)",
     "            slots, probs = text_layer(slots, txt_bias, txt_embeds)\n"
     "            slots, _ = self_layer(slots, self_bias=slot_bias)",
     "the IQA's instruction cross-attention before its self-attention"),
    ("qad/env/expert.py", "cost = graph.dist[node, cand] + graph.dist[cand][:, goals].min(axis=1)",
     "cost = graph.dist[cand][:, goals].min(axis=1)", "the expert's cost reduced to d(n, goal)"),
    ("qad/env/expert.py", "return int(cand[int(np.argmin(cost))])",
     "return int(cand[len(cost) - 1 - int(np.argmin(cost[::-1]))])", "the expert's ties going to the last argmin"),
]


def main() -> int:
    missed = 0
    for rel, text, bug, what in MUTANTS:
        with tempfile.TemporaryDirectory() as tmp:
            src = Path(tmp) / "src"
            shutil.copytree(ROOT / "src", src, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
            path = src / rel
            code = path.read_text()
            if text not in code:
                print(f"STALE  {what}: its line is no longer in {rel}")
                missed += 1
                continue
            path.write_text(code.replace(text, bug))
            env = dict(os.environ, PYTHONPATH=str(src), OMP_NUM_THREADS="1")
            proc = subprocess.run(
                [sys.executable, "-m", "pytest", "tests/test_net.py", "-q", "-x", "-p", "no:cacheprovider"],
                cwd=ROOT, env=env, capture_output=True, text=True,
            )
            caught = proc.returncode != 0
            if not bug:  # the control
                print(f"{'BROKEN' if caught else 'PASSES'} {what}")
                missed += caught
                continue
            missed += not caught
            print(f"{'CAUGHT' if caught else 'MISSED'} {what}")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
