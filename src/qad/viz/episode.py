"""The episode viewer: one model (or a teacher and its student) on one episode, decision by decision.

:func:`episode_record` runs the model greedily (``mode="argmax"``) on one episode and returns a JSON-able
dict; :func:`write_episode_html` turns it into one self-contained HTML page (the record as inline JSON,
an inline script that draws SVG; no server, network or external file). A step slider shows at each
decision: the top-down map of the agent's floor (viewpoints at their graph positions, edges, visited
nodes, the frontier, the reference path, the goals, the agent), the candidates' fused / local / global
scores, the instruction coloured by the aligner's attention over its tokens (IQA's cross-attention to
the text, last layer, averaged over heads and slots) and, with a student, the cosine similarity of the
teacher's and the student's query slots at that step (the student follows the teacher's states).

Which score is which node (``qad.models.NavOutputs``): ``fused_logits``/``global_logits`` ``[N]`` index map
rows, row 0 = STOP and row r >= 1 the graph node ``StepRecord.nodes[r - 1]``; valid are STOP and the
unvisited map nodes (the frontier). ``local_logits`` ``[1+V]``: 0 = STOP, 1 + i = panorama token i, whose
first tokens are the candidates, the current node's neighbours in ``graph.candidates_idx`` order. Masked
entries hold ``MASK_VALUE``; they are left out (``null``) here. Probabilities are softmaxes over each
score's valid entries. The page reads ``#step=k`` from its URL and exposes ``window.qadSetStep(k)``; the
shown step is in the ``data-step`` attribute of ``<body>``.
"""

from __future__ import annotations

import html
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..paths import atomic_write_text
from .trajectory import floor_assignment

RECORD_VERSION = 1


def _rollout():
    """The agent loop, from wherever it lives now (``qad.agent`` after the move, else ``qad.train``)."""
    from ..agent.rollout import rollout

    return rollout


def _num(x: float) -> float | None:
    x = float(x)
    return round(x, 5) if math.isfinite(x) else None


def _softmax(values: list[float]) -> list[float]:
    if not values:
        return []
    v = np.asarray(values, dtype=np.float64)
    e = np.exp(v - v.max())
    return (e / e.sum()).tolist()


def _text_attention(outputs, length: int) -> list[float | None] | None:
    """IQA's attention over the instruction's tokens: last layer, mean over heads and slots, ``[L]``."""
    layers = (outputs.attentions or {}).get("iqa_text")
    if not layers:
        return None
    att = layers[-1][0].float().mean(dim=(0, 1))[:length]  # [B,H,K,L] -> [L]
    return [_num(a) for a in att.tolist()]


def _slots(outputs) -> torch.Tensor | None:
    if outputs.q_local is None or outputs.q_global is None:
        return None
    return torch.cat([outputs.q_local[0], outputs.q_global[0]], dim=0).float()


def _similarity(teacher_out, student_out, projection) -> dict | None:
    """Cosine similarity ``[K_T, K_S]`` of the two models' query slots (the student's through its NTD
    projection when the widths differ), or None when a model has no slots or the widths cannot meet."""
    from .queries import cosine_matrix

    t, s = _slots(teacher_out), _slots(student_out)
    if t is None or s is None:
        return None
    if projection is not None and s.shape[-1] != t.shape[-1]:
        with torch.no_grad():
            s = projection(s[None])[0].float()
    if s.shape[-1] != t.shape[-1]:
        return None
    m = cosine_matrix(t.detach().numpy(), s.detach().numpy())
    return {
        "matrix": [[_num(x) for x in row] for row in m.tolist()],
        "teacher_local": int(teacher_out.q_local.shape[1]),
        "student_local": int(student_out.q_local.shape[1]),
    }


def _scores(graph, outputs, nodes: list[int], current: int) -> list[dict]:
    """The step's candidates: STOP and every frontier node with fused/global scores, plus the current node's
    neighbours with local scores (a visited neighbour only has a local score: going back)."""
    fused = outputs.fused_logits[0].float().tolist()
    glob = outputs.global_logits[0].float().tolist()
    local = outputs.local_logits[0].float().tolist()
    fused_ok = outputs.fused_mask[0].tolist()
    local_ok = outputs.local_mask[0].tolist()
    rows = [r for r in range(len(fused)) if fused_ok[r]]
    entries: dict[int | None, dict[str, Any]] = {}
    for r in rows:
        node = None if r == 0 else nodes[r - 1]
        entries[node] = {
            "node": node,
            "label": "STOP" if node is None else graph.viewpoints[node],
            "fused": _num(fused[r]),
            "global": _num(glob[r]),
            "local": None,
        }
    entries.setdefault(None, {"node": None, "label": "STOP", "fused": None, "global": None, "local": None})
    if local_ok[0]:
        entries[None]["local"] = _num(local[0])
    for i, cand in enumerate(graph.candidates_idx(current)):
        if 1 + i < len(local) and local_ok[1 + i]:
            node = graph.index[cand.viewpoint]
            entry = entries.setdefault(
                node, {"node": node, "label": cand.viewpoint, "fused": None, "global": None, "local": None}
            )
            entry["local"] = _num(local[1 + i])
    out = list(entries.values())
    for key in ("fused", "global", "local"):
        have = [e for e in out if e[key] is not None]
        for e, p in zip(have, _softmax([e[key] for e in have])):
            e[f"{key}_p"] = _num(p)
        for e in out:
            e.setdefault(f"{key}_p", None)
    return out


def _greedy(model, student, data, episode, max_steps: int):
    """The rollout of ``model`` (``student`` following its states) on ``episode``, greedy, attentions kept, both
    models in eval mode meanwhile."""
    from ..agent.envs import env_for

    models = [model] + ([student] if student is not None else [])
    env = env_for(data, max_steps, *models)
    was = [m.training for m in models]
    for m in models:
        m.eval()
    try:
        with torch.no_grad():
            return _rollout()(
                model,
                env,
                [episode],
                data.tokenizer,
                mode="argmax",
                followers=[student] if student is not None else [],
                attentions=True,
            )
    finally:
        for m, w in zip(models, was):
            m.train(w)


def _tokens(data, episode) -> list[str]:
    """The instruction's tokens as the text encoder's tokenizer spells them (else their ids as text)."""
    token_ids = list(episode.token_ids or data.tokenizer.encode(episode.instruction))
    return (
        data.tokenizer._tok.convert_ids_to_tokens(token_ids)
        if hasattr(data.tokenizer, "_tok")
        else [str(t) for t in token_ids]
    )


def _step(graph, k: int, st, route: list[int], tokens: list[str], student, projection) -> dict:
    """One decision's record: the agent's position, visited nodes, frontier and route so far (``route`` grows to
    the current node), its action, the candidates' scores, the text attention and the student's view."""
    current, nodes = int(st.current[0]), list(st.nodes[0])
    out = st.outputs
    fused = out.fused_logits[0].float()
    choice = int(fused.argmax())
    action = None if choice == 0 else nodes[choice - 1]
    visited = sorted(n for n, r in zip(nodes, out.fused_mask[0, 1:].tolist()) if not r)
    frontier = [n for n, r in zip(nodes, out.fused_mask[0, 1:].tolist()) if r]
    if current != route[-1]:
        route += graph.path_idx(route[-1], current)[1:]
    step = {
        "step": k,
        "position": current,
        "visited": visited,
        "frontier": frontier,
        "route": list(route),
        "action": action,
        "action_label": "STOP" if action is None else graph.viewpoints[action],
        "stop_p": _num(float(torch.softmax(fused, -1)[0])),
        "candidates": _scores(graph, out, nodes, current),
        "text_attention": _text_attention(out, len(tokens)),
    }
    if student is not None:
        s_out = st.follower_outputs[0]
        s_fused = s_out.fused_logits[0].float()
        step["student"] = {
            "candidates": _scores(graph, s_out, nodes, current),
            "action": None if int(s_fused.argmax()) == 0 else nodes[int(s_fused.argmax()) - 1],
            "text_attention": _text_attention(s_out, len(tokens)),
        }
        step["query_similarity"] = _similarity(out, s_out, projection)
    return step


def _graph_record(graph) -> dict:
    """The scan's viewpoints, their x, y, their floors and the undirected edges."""
    floor = floor_assignment(graph.positions[:, 2])
    edges = sorted({(min(i, j), max(i, j)) for i in range(len(graph.viewpoints)) for j in graph.adjacency[i]})
    return {
        "viewpoints": list(graph.viewpoints),
        "xy": [[_num(x), _num(y)] for x, y in graph.positions[:, :2].tolist()],
        "floor": floor.tolist(),
        "edges": [list(e) for e in edges],
    }


def episode_record(
    model,
    data,
    episode,
    student=None,
    projection=None,
    max_steps: int | None = None,
    names: tuple[str, str] = ("teacher", "student"),
    title: str | None = None,
) -> dict:
    """Run ``model`` greedily on ``episode`` (a ``qad.data.annotations.Episode`` of ``data``, a
    ``qad.train.trainer.Data``) and return the viewer's JSON-able record. ``student`` (optional) scores
    the same states; ``projection`` maps its queries to the teacher's width (a distilled student's
    ``QueryProjection``). ``max_steps`` defaults to the dataset's step limit."""
    if max_steps is None:
        from ..train.tasks import get_task

        max_steps = get_task(episode.dataset).max_steps
    graph = data.graphs[episode.scan]
    res = _greedy(model, student, data, episode, max_steps)
    tokens = _tokens(data, episode)
    steps = []
    route = [graph.index[episode.path[0]]]
    for k, st in enumerate(res.steps):
        if not bool(st.active[0]):
            break
        steps.append(_step(graph, k, st, route, tokens, student, projection))
    trajectory = [t[0] for t in res.trajectories[0]["trajectory"]]
    return {
        "version": RECORD_VERSION,
        "title": title or f"{episode.dataset} {episode.instr_id} (scan {episode.scan})",
        "dataset": episode.dataset,
        "instr_id": episode.instr_id,
        "scan": episode.scan,
        "instruction": episode.instruction,
        "tokens": tokens,
        "models": list(names[: 1 + (student is not None)]),
        "graph": _graph_record(graph),
        "start": graph.index[episode.path[0]],
        "reference": [graph.index[v] for v in episode.path] if episode.has_goal else [],
        "goals": [graph.index[g] for g in (episode.goals or [])],
        "trajectory": [graph.index[v] for v in trajectory],
        "stop": graph.index[trajectory[-1]],
        "steps": steps,
    }


def episode_record_from_runs(
    run, data_root, split: str, instr_id: str, student_run=None, dataset: str = "r2r", data=None
) -> dict:
    """:func:`episode_record` of run ``run`` (a run or checkpoint folder) and optionally ``student_run`` on
    episode ``instr_id`` of ``split``. ``data`` reuses loaded data."""
    from ..data.annotations import annotation_file
    from ..errors import DataError
    from ..train.distill import load_query_projection
    from ..train.runs import checkpoint_dir, load_run_model

    if data is None:  # an unknown episode is refused before either model is loaded (seconds each)
        from ..data.annotations import load_episode_file
        from ..train.data import is_split_file

        source = Path(split) if is_split_file(split) else annotation_file(data_root, dataset, split)
        if instr_id not in {e.instr_id for e in load_episode_file(source, dataset, data_root)}:
            raise DataError(source, "no such episode in this split", record=instr_id)
    model = load_run_model(run)
    student = load_run_model(student_run) if student_run is not None else None
    projection = load_query_projection(checkpoint_dir(student_run)) if student_run is not None else None
    if data is None:
        from ..train.data import load_data

        cfg = model.config
        data = load_data(
            data_root,
            dataset,
            [split],
            img_feat_dim=cfg.img_feat_dim,
            obj_feat_dim=cfg.obj_feat_dim or cfg.img_feat_dim,
        )
    episode = next((e for e in data.splits[split] if e.instr_id == instr_id), None)
    if episode is None:
        raise DataError(annotation_file(data.root, dataset, split), "no such episode in this split", record=instr_id)
    names = (Path(run).name if Path(run).name not in ("best", "last") else Path(run).parent.name, "student")
    if student_run is not None:
        sname = Path(student_run).name
        names = (names[0], Path(student_run).parent.name if sname in ("best", "last") else sname)
        if names[0] == names[1]:
            names = ("teacher", "student")
    return episode_record(
        model,
        data,
        episode,
        student=student,
        projection=projection,
        names=names,
        title=f"{dataset} {split} {instr_id} (scan {episode.scan})",
    )


def _asset(name: str) -> str:
    """The text of the viewer's package data file ``qad/viz/assets/<name>`` (``episode.css``, ``episode.js``)."""
    from importlib.resources import files

    return files("qad.viz").joinpath("assets").joinpath(name).read_text(encoding="utf-8")


def _inline_json(record: dict) -> str:
    """The record as JSON safe inside ``<script type="application/json">`` (no ``</`` or ``<!--``)."""
    return json.dumps(record, separators=(",", ":"), allow_nan=False).replace("<", "\\u003c").replace(">", "\\u003e")


def episode_html(record: dict) -> str:
    """The viewer page of ``record`` (see :func:`episode_record`) as one self-contained HTML string."""
    title = html.escape(record.get("title", "episode"))
    two = len(record.get("models", [])) > 1
    student = '<div class="panel"><svg id="student-scores" width="420" height="60"></svg></div>' if two else ""
    sim = (
        '<div class="panel" id="sim-panel"><h2>query-slot similarity (cosine, teacher rows × student columns)'
        '</h2><svg id="similarity" width="300" height="200"></svg></div>'
        if two
        else ""
    )
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{title}</title>
<style>
{_asset("episode.css")}</style>
</head>
<body data-step="0">
<h1>{title}</h1>
<div id="instruction"></div>
<div class="note" id="att-note"></div>
<div id="controls">
<button id="prev" type="button">◀</button>
<input id="slider" type="range" min="0" max="0" step="1" value="0" aria-label="decision step">
<button id="next" type="button">▶</button>
<span id="step-label"></span>
<span id="status"></span>
</div>
<div id="layout">
<div class="panel"><svg id="map" width="560" height="480" viewBox="0 0 560 480"></svg></div>
<div class="panel"><svg id="scores" width="420" height="60"></svg></div>
{student}
{sim}
</div>
<p class="note" id="summary"></p>
<script type="application/json" id="qad-record">{_inline_json(record)}</script>
<script>
{_asset("episode.js")}</script>
</body>
</html>
"""


def write_episode_html(record: dict, path: str | os.PathLike) -> Path:
    """Write the viewer page of ``record`` to ``path`` atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, episode_html(record))
    return path


def episode_pages(out_dir, run, data, split: str, episodes, student_run=None, folder: str = "episodes"):
    """Write one viewer page per episode under ``out_dir/folder`` and return the report
    :class:`~qad.viz.report.Section` that links them (links relative to ``out_dir``)."""
    from .report import Section

    links = []
    for ep in episodes:
        record = episode_record_from_runs(
            run, data.root, split, ep.instr_id, student_run=student_run, dataset=ep.dataset, data=data
        )
        name = "".join(c if c.isalnum() or c in "-_." else "_" for c in ep.instr_id)
        write_episode_html(record, Path(out_dir) / folder / f"{name}.html")
        links.append(f"- [{ep.instr_id}]({folder}/{name}.html): {len(record['steps'])} decisions")
    return Section(
        "Episode viewer",
        "Each page steps through one episode's decisions (map, candidate scores, "
        "the instruction's attention, the teacher/student query similarity):\n\n" + "\n".join(links),
    )
