"""Two ONNX ``navigate`` graphs of one navigator, side by side: their node counts after ONNX Runtime's optimiser
and their time on the same real-episode feeds (captured from greedy rollouts of the current export), interleaved,
CPU time at one thread. For a change to the model's code that should leave its values alone and shrink the graph.

Usage: python research/onnx_graph_ab.py OLD_EXPORT_DIR [--run src/qad/demo_weights/student] [--data-root
~/.cache/qad/world/small-seed0-v5] [--episodes 20] [--passes 7]   (OLD_EXPORT_DIR: `qad export onnx` of the same
weights made before the change, e.g. from a checkout of the previous commit)
"""

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _optimised_nodes(path: Path, workdir: str) -> int:
    import onnx
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.optimized_model_filepath = str(Path(workdir) / f"{path.parent.name}-opt.onnx")
    ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    return len(onnx.load(opts.optimized_model_filepath).graph.node)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("old_export", help="an export folder (navigate.onnx) made before the change")
    parser.add_argument("--run", default="src/qad/demo_weights/student")
    parser.add_argument("--data-root", default=str(Path.home() / ".cache/qad/world/small-seed0-v5"))
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--passes", type=int, default=7)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    from qad.agent.engine import Engine, greedy_rollout
    from qad.agent.envs import env_for
    from qad.eval.rollouts import validation_episodes
    from qad.export.onnx import _numpy, _session
    from qad.train.runs import run_model_and_data

    model, data, cfg = run_model_and_data(Path(args.run), "val_unseen", args.data_root, None, "cpu", None, None)
    work = tempfile.mkdtemp()
    engine = Engine(model.eval(), "onnxruntime", threads=1, workdir=work)
    feeds = []
    run = engine.net._run

    def capture(graph, tensors):
        if graph == "navigate":
            feeds.append(dict(tensors))
        return run(graph, tensors)

    engine.net._run = capture
    env = env_for(data, cfg.max_steps, model)
    for episode in validation_episodes(data.splits["val_unseen"], args.episodes, "spread"):
        greedy_rollout(engine, env, [episode], data.tokenizer)
    paths = [Path(args.old_export) / "navigate.onnx", Path(work) / "onnx" / "navigate.onnx"]
    sessions = [_session(p, 1) for p in paths]
    names = [i.name for i in sessions[0].get_inputs()]
    inputs = [{k: _numpy(v) for k, v in f.items() if k in names} for f in feeds]
    outs = [s.run(None, inputs[len(inputs) // 2]) for s in sessions]
    diff = max(float(np.abs(a - b).max()) for a, b in zip(*outs) if a.dtype == np.float32)
    times: list[list[float]] = [[], []]
    for _ in range(args.passes):
        for i, session in enumerate(sessions):
            start = time.process_time()
            for f in inputs:
                session.run(None, f)
            times[i].append((time.process_time() - start) / len(inputs) * 1e3)
    print(f"{len(inputs)} navigate steps of {args.episodes} episodes; outputs max |diff| {diff:.3g}")
    for label, path, t in zip(("before", "after"), paths, times):
        med = statistics.median(t)
        print(f"{label}: {_optimised_nodes(path, work)} nodes after optimisation, {med:.3f} ms a step "
              f"(spread {(max(t) - min(t)) / med:.1%}), {path}")


if __name__ == "__main__":
    main()
