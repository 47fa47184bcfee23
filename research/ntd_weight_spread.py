"""How far NTD's adaptive slot weights are from uniform, for a teacher and a student on the same teacher-forced
states: per branch, the weights' max / min ratio within a step, their total-variation distance from 1/K, and the
per-slot cosines m_k = cos(q_t[k], q_s[k]) they come from (``qad.train.distill.ntd_weights``: w = (1 - sigmoid(m))
normalised). If the weights are within a few percent of uniform, the adaptive and the uniform ablation are the
same loss up to that much, and an ablation run can only measure noise.

Usage: python research/ntd_weight_spread.py TEACHER_RUN STUDENT_RUN [STUDENT_RUN ...] --data-root ROOT
[--split train] [--episodes 64], e.g. `/work/runs/s21/teacher2250 /work/runs/s21/distill --data-root
/work/runs/world-full` (a distilled student is read through its NTD query projection; a student trained alone, or a
fresh one with `fresh:PRESET`, has none, so its queries must have the teacher's width).
"""

import argparse
from pathlib import Path

import numpy as np
import torch

from qad.agent.envs import env_for
from qad.agent.rollout import rollout
from qad.eval.rollouts import validation_episodes
from qad.models import Navigator, get_config
from qad.train.data import load_data
from qad.train.distill import QueryProjection, load_query_projection, ntd_weights
from qad.train.runs import load_run_model


def _student(spec: str, d_teacher: int):
    """A run folder, or ``fresh:PRESET`` (a new model of that preset, seed 0, with a fresh projection)."""
    if spec.startswith("fresh:"):
        torch.manual_seed(0)
        model = Navigator(get_config(spec[len("fresh:") :]))
        d = model.config.hidden_size
        return model.eval(), (QueryProjection(d, d_teacher).eval() if d != d_teacher else None)
    best = Path(spec) / "best"
    return load_run_model(spec).eval(), load_query_projection(best if best.is_dir() else spec)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("teacher", help="the teacher's run folder (its best/)")
    parser.add_argument("students", nargs="+", help="student run folders, or fresh:PRESET")
    parser.add_argument("--data-root", required=True)
    parser.add_argument("--split", default="train")
    parser.add_argument("--episodes", type=int, default=64, help="evenly spread over the split")
    parser.add_argument("--batch-size", type=int, default=16)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    data = load_data(args.data_root, "r2r", [args.split], progress=False)
    teacher = load_run_model(args.teacher).eval()
    episodes = validation_episodes(data.splits[args.split], args.episodes, "spread")
    print(f"{args.split}: {len(episodes)} episodes, teacher-forced (the states NTD trains on); K slots per branch")
    print("| student | branch | steps | cos(q_t[k], q_s[k]) mean (sd over k) | w max/min, median | TV from uniform |")
    print("|---|---|---:|---|---|---:|")
    for spec in args.students:
        student, projection = _student(spec, teacher.config.hidden_size)
        env = env_for(data, 15, student, teacher)
        rows: dict = {"local": [], "global": []}
        with torch.no_grad():
            for i in range(0, len(episodes), args.batch_size):
                batch = episodes[i : i + args.batch_size]
                res = rollout(student, env, batch, data.tokenizer, "teacher", followers=[teacher])
                for step in res.steps:
                    active = step.active.bool()
                    for branch in rows:
                        q_t = getattr(step.follower_outputs[0], f"q_{branch}")[active]
                        q_s = getattr(step.outputs, f"q_{branch}")[active]
                        if projection is not None:
                            q_s = projection(q_s)
                        w = ntd_weights(q_t, q_s)
                        cos = torch.nn.functional.cosine_similarity(q_t, q_s, dim=-1)
                        rows[branch].append((w.numpy(), cos.numpy()))
        for branch, parts in rows.items():
            w = np.concatenate([p[0] for p in parts])  # [steps, K]
            cos = np.concatenate([p[1] for p in parts])
            k = w.shape[1]
            ratio = w.max(1) / w.min(1)
            tv = 0.5 * np.abs(w - 1.0 / k).sum(1)
            print(
                f"| {spec} | {branch} | {len(w)} | {cos.mean():.3f} ({cos.std(1).mean():.3f}) | "
                f"{ratio.max():.3f}, {np.median(ratio):.3f} | {tv.mean():.4f} |"
            )


if __name__ == "__main__":
    main()
