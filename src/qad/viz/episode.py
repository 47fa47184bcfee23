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
    from ..env import NavEnv

    if max_steps is None:
        from ..train.tasks import get_task

        max_steps = get_task(episode.dataset).max_steps
    graph = data.graphs[episode.scan]
    env = NavEnv(data.graphs, data.features, max_steps=max_steps, objects=data.objects)
    models = [model] + ([student] if student is not None else [])
    was = [m.training for m in models]
    for m in models:
        m.eval()
    try:
        with torch.no_grad():
            res = _rollout()(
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

    token_ids = list(episode.token_ids or data.tokenizer.encode(episode.instruction))
    tokens = (
        data.tokenizer._tok.convert_ids_to_tokens(token_ids)
        if hasattr(data.tokenizer, "_tok")
        else [str(t) for t in token_ids]
    )
    floor = floor_assignment(graph.positions[:, 2])
    edges = sorted({(min(i, j), max(i, j)) for i in range(len(graph.viewpoints)) for j in graph.adjacency[i]})
    steps = []
    route = [graph.index[episode.path[0]]]
    for k, st in enumerate(res.steps):
        if not bool(st.active[0]):
            break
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
        steps.append(step)
    trajectory = [t[0] for t in res.trajectories[0]["trajectory"]]
    return {
        "version": RECORD_VERSION,
        "title": title or f"{episode.dataset} {episode.instr_id} (scan {episode.scan})",
        "dataset": episode.dataset,
        "instr_id": episode.instr_id,
        "scan": episode.scan,
        "instruction": episode.instruction,
        "tokens": tokens,
        "models": list(names[: len(models)]),
        "graph": {
            "viewpoints": list(graph.viewpoints),
            "xy": [[_num(x), _num(y)] for x, y in graph.positions[:, :2].tolist()],
            "floor": floor.tolist(),
            "edges": [list(e) for e in edges],
        },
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


CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 1em 1.5em; color: #222; }
h1 { font-size: 1.25em; margin: 0 0 .4em 0; }
#controls { display: flex; align-items: center; gap: .6em; margin: .4em 0 .8em 0; }
#slider { width: 420px; }
#layout { display: flex; flex-wrap: wrap; gap: 1.2em; align-items: flex-start; }
.panel { border: 1px solid #ddd; border-radius: 4px; padding: .5em; background: #fff; }
.panel h2 { font-size: .95em; margin: 0 0 .3em 0; color: #444; }
#instruction { max-width: 1160px; line-height: 1.9; margin-bottom: .6em; }
#instruction span.tok { padding: .1em .15em; border-radius: 3px; margin-right: 1px; }
.note { color: #777; font-size: .85em; }
#status { font-size: .9em; color: #333; }
"""

SCRIPT = r"""
(function () {
  "use strict";
  var R = JSON.parse(document.getElementById("qad-record").textContent);
  var NS = document.getElementById("map").namespaceURI;   // the inline <svg>'s namespace
  var G = R.graph, N = G.viewpoints.length, STEPS = R.steps;
  var COLORS = {fused: "#1f77b4", local: "#ff7f0e", global: "#2ca02c"};

  function el(name, attrs, parent) {
    var e = document.createElementNS(NS, name);
    for (var k in attrs) { if (attrs[k] !== null && attrs[k] !== undefined) e.setAttribute(k, attrs[k]); }
    if (parent) parent.appendChild(e);
    return e;
  }
  function txt(parent, x, y, s, attrs) {
    var t = el("text", Object.assign({x: x, y: y, "font-size": 11}, attrs || {}), parent);
    t.textContent = s;
    return t;
  }
  function clear(node) { while (node.firstChild) node.removeChild(node.firstChild); }
  function fmt(v) { return v === null || v === undefined ? "–" : v.toFixed(2); }

  // per-floor bounds of the map (fixed, so the picture does not jump while the agent stays on a floor)
  var bounds = {};
  for (var i = 0; i < N; i++) {
    var f = G.floor[i], p = G.xy[i], b = bounds[f];
    if (!b) { b = bounds[f] = {x0: p[0], x1: p[0], y0: p[1], y1: p[1]}; }
    b.x0 = Math.min(b.x0, p[0]); b.x1 = Math.max(b.x1, p[0]);
    b.y0 = Math.min(b.y0, p[1]); b.y1 = Math.max(b.y1, p[1]);
  }
  var MAP_W = 560, MAP_H = 480, PAD = 28;

  function projector(f) {
    var b = bounds[f], w = Math.max(b.x1 - b.x0, 1), h = Math.max(b.y1 - b.y0, 1);
    var s = Math.min((MAP_W - 2 * PAD) / w, (MAP_H - 2 * PAD - 20) / h);
    var ox = (MAP_W - s * w) / 2, oy = (MAP_H - 20 - s * h) / 2 + 20;
    return function (i) { return [ox + (G.xy[i][0] - b.x0) * s, oy + (b.y1 - G.xy[i][1]) * s]; };
  }
  function star(cx, cy, r) {
    var pts = [];
    for (var k = 0; k < 10; k++) {
      var a = Math.PI / 2 + k * Math.PI / 5, rr = k % 2 ? r * 0.45 : r;
      pts.push((cx + rr * Math.cos(a)).toFixed(1) + "," + (cy - rr * Math.sin(a)).toFixed(1));
    }
    return pts.join(" ");
  }
  function polyline(svg, idx, P, f, attrs) {
    var pts = [];
    function flush() { if (pts.length > 1) el("polyline", Object.assign({points: pts.join(" "), fill: "none"}, attrs), svg); pts = []; }
    for (var k = 0; k < idx.length; k++) {
      if (G.floor[idx[k]] !== f) { flush(); continue; }
      var q = P(idx[k]); pts.push(q[0].toFixed(1) + "," + q[1].toFixed(1));
    }
    flush();
  }

  function drawMap(s) {
    var svg = document.getElementById("map");
    clear(svg);
    var f = G.floor[s.position], P = projector(f);
    el("rect", {x: 0, y: 0, width: MAP_W, height: MAP_H, fill: "#fcfcfc"}, svg);
    var floors = Object.keys(bounds).length;
    txt(svg, 8, 15, "step " + s.step + (floors > 1 ? " · floor " + (f + 1) + " of " + floors : ""), {"font-weight": "bold"});
    G.edges.forEach(function (e) {
      if (G.floor[e[0]] !== f || G.floor[e[1]] !== f) return;
      var a = P(e[0]), b = P(e[1]);
      el("line", {x1: a[0], y1: a[1], x2: b[0], y2: b[1], stroke: "#cfcfcf", "stroke-width": 1.2}, svg);
    });
    polyline(svg, R.reference, P, f, {stroke: "#2ca02c", "stroke-width": 9, "stroke-opacity": 0.3,
      "stroke-linecap": "round", "stroke-linejoin": "round", "class": "reference"});
    polyline(svg, s.route, P, f, {stroke: "#1f77b4", "stroke-width": 2.5, "class": "route"});
    var visited = {}, frontier = {};
    s.visited.forEach(function (n) { visited[n] = true; });
    s.frontier.forEach(function (n) { frontier[n] = true; });
    for (var i = 0; i < N; i++) {
      if (G.floor[i] !== f) continue;
      var q = P(i), cls = visited[i] ? "visited" : frontier[i] ? "frontier" : "node";
      el("circle", {cx: q[0], cy: q[1], r: visited[i] ? 5 : frontier[i] ? 5.5 : 3,
        fill: visited[i] ? "#1f77b4" : frontier[i] ? "#fff" : "#cfcfcf",
        stroke: frontier[i] ? "#ff7f0e" : "none", "stroke-width": 2, "class": cls, "data-node": i}, svg);
    }
    R.goals.forEach(function (g) {
      if (G.floor[g] !== f) return;
      var q = P(g);
      el("polygon", {points: star(q[0], q[1], 11), fill: "gold", stroke: "#000", "stroke-width": 0.8, "class": "goal"}, svg);
    });
    if (G.floor[R.start] === f) {
      var q0 = P(R.start);
      el("polygon", {points: [q0[0], q0[1] - 9, q0[0] - 8, q0[1] + 6, q0[0] + 8, q0[1] + 6].join(" "),
        fill: "none", stroke: "#000", "stroke-width": 1.5, "class": "start"}, svg);
    }
    var here = P(s.position);
    if (s.action !== null && G.floor[s.action] === f) {
      var t = P(s.action);
      el("line", {x1: here[0], y1: here[1], x2: t[0], y2: t[1], stroke: "#d62728", "stroke-width": 2.5,
        "stroke-dasharray": "6 4", "marker-end": "url(#arrow)", "class": "action"}, svg);
    }
    el("circle", {cx: here[0], cy: here[1], r: 9, fill: "#d62728", stroke: "#000", "stroke-width": 1.5,
      "class": "agent", "data-node": s.position}, svg);
    if (s.action === null) txt(svg, here[0] > MAP_W - 60 ? here[0] - 46 : here[0] + 12, here[1] - 12, "STOP",
      {fill: "#d62728", "font-weight": "bold", "class": "stop-label"});
    var defs = el("defs", {}, svg), m = el("marker", {id: "arrow", viewBox: "0 0 10 10", refX: 9, refY: 5,
      markerWidth: 6, markerHeight: 6, orient: "auto-start-reverse"}, defs);
    el("path", {d: "M0,0 L10,5 L0,10 z", fill: "#d62728"}, m);
    var ly = MAP_H - 10, lx = 8;
    [["#d62728", "agent"], ["#1f77b4", "visited"], ["#ff7f0e", "frontier"], ["#2ca02c", "reference"], ["gold", "goal"]]
      .forEach(function (it) {
        el("rect", {x: lx, y: ly - 9, width: 10, height: 10, fill: it[0]}, svg);
        txt(svg, lx + 14, ly, it[1], {"font-size": 10}); lx += 14 + it[1].length * 6 + 14;
      });
  }

  function drawScores(svg, cands, title) {
    clear(svg);
    var rows = cands.slice().sort(function (a, b) {
      var x = a.fused_p === null ? -1 : a.fused_p, y = b.fused_p === null ? -1 : b.fused_p;
      return y - x;
    });
    var rowH = 46, W = 420, L = 118, BW = W - L - 80;
    svg.setAttribute("height", 34 + rows.length * rowH);
    svg.setAttribute("width", W);
    txt(svg, 4, 14, title, {"font-weight": "bold"});
    var lx = 150;
    ["fused", "local", "global"].forEach(function (k) {
      el("rect", {x: lx, y: 5, width: 10, height: 10, fill: COLORS[k]}, svg);
      txt(svg, lx + 13, 14, k, {"font-size": 10}); lx += 62;
    });
    rows.forEach(function (c, r) {
      var y = 30 + r * rowH;
      var label = c.label.length > 16 ? c.label.slice(0, 15) + "…" : c.label;
      txt(svg, 4, y + 22, label, {"font-size": 11, "font-family": "monospace", "class": "cand-label"});
      ["fused", "local", "global"].forEach(function (k, j) {
        var p = c[k + "_p"], yy = y + j * 13;
        el("rect", {x: L, y: yy, width: BW, height: 11, fill: "#f1f1f1"}, svg);
        if (p !== null) el("rect", {x: L, y: yy, width: Math.max(1, BW * p), height: 11, fill: COLORS[k],
          "class": "bar bar-" + k, "data-p": p}, svg);
        txt(svg, L + BW + 4, yy + 10, p === null ? "–" : (100 * p).toFixed(0) + "% (" + fmt(c[k]) + ")", {"font-size": 9});
      });
    });
  }

  function drawText(s) {
    var box = document.getElementById("instruction");
    clear(box);
    var att = s.text_attention, max = 0, min = Infinity;
    if (att) att.forEach(function (a) { if (a !== null) { max = Math.max(max, a); min = Math.min(min, a); } });
    R.tokens.forEach(function (t, i) {
      var span = document.createElement("span");
      span.className = "tok";
      span.textContent = t;
      if (att && max > 0 && att[i] !== null) {
        var w = max > min ? (att[i] - min) / (max - min) : 0;
        span.style.background = "rgba(214, 39, 40, " + (0.08 + 0.77 * w).toFixed(3) + ")";
        span.title = "attention " + att[i].toFixed(4);
      }
      box.appendChild(span);
      box.appendChild(document.createTextNode(" "));
    });
    document.getElementById("att-note").textContent = att ? "colour: the aligner's (IQA) attention to each token, " +
      "last layer, mean over heads and query slots (lightest " + min.toFixed(3) + ", darkest " + max.toFixed(3) + ")" :
      "this model exposes no instruction attention (no IQA)";
  }

  function colour(v) {   // -1 blue, 0 white, +1 red
    v = Math.max(-1, Math.min(1, v === null ? 0 : v));
    var a = Math.round(255 * (1 - Math.abs(v)));
    return v >= 0 ? "rgb(255," + a + "," + a + ")" : "rgb(" + a + "," + a + ",255)";
  }

  function drawSimilarity(s) {
    var svg = document.getElementById("similarity"), panel = document.getElementById("sim-panel");
    if (!svg) return;
    clear(svg);
    var q = s.query_similarity;
    if (!q) { panel.style.display = R.models.length > 1 ? "" : "none";
      txt(svg, 4, 14, "no comparable query slots at this step"); return; }
    var M = q.matrix, K = M.length, J = M[0].length, cell = Math.max(8, Math.min(26, Math.floor(300 / Math.max(K, J))));
    var ox = 40, oy = 22;
    svg.setAttribute("width", ox + J * cell + 70);
    svg.setAttribute("height", oy + K * cell + 30);
    txt(svg, ox, 14, R.models[1] + " slot →", {"font-size": 10});
    for (var i = 0; i < K; i++) {
      for (var j = 0; j < J; j++) {
        var r = el("rect", {x: ox + j * cell, y: oy + i * cell, width: cell - 1, height: cell - 1, fill: colour(M[i][j]),
          "class": "sim-cell", "data-v": M[i][j]}, svg);
        var t = el("title", {}, r); t.textContent = R.models[0] + " slot " + i + " · " + R.models[1] + " slot " + j + ": " + fmt(M[i][j]);
      }
    }
    el("line", {x1: ox, x2: ox + J * cell, y1: oy + q.teacher_local * cell - 0.5, y2: oy + q.teacher_local * cell - 0.5, stroke: "#000"}, svg);
    el("line", {y1: oy, y2: oy + K * cell, x1: ox + q.student_local * cell - 0.5, x2: ox + q.student_local * cell - 0.5, stroke: "#000"}, svg);
    txt(svg, 2, oy + 10, "local", {"font-size": 9});
    txt(svg, 2, oy + q.teacher_local * cell + 10, "global", {"font-size": 9});
    var gx = ox + J * cell + 12;
    for (var k = 0; k <= 10; k++) {
      el("rect", {x: gx, y: oy + k * 10, width: 12, height: 10, fill: colour(1 - k / 5)}, svg);
    }
    txt(svg, gx + 16, oy + 9, "+1", {"font-size": 9});
    txt(svg, gx + 16, oy + 58, "0", {"font-size": 9});
    txt(svg, gx + 16, oy + 110, "−1", {"font-size": 9});
  }

  function setStep(k) {
    k = Math.max(0, Math.min(STEPS.length - 1, Math.round(Number(k) || 0)));
    var s = STEPS[k];
    document.body.setAttribute("data-step", k);
    document.getElementById("slider").value = k;
    document.getElementById("step-label").textContent = "decision " + (k + 1) + " of " + STEPS.length;
    drawMap(s);
    drawScores(document.getElementById("scores"), s.candidates, R.models[0] + " scores");
    var ss = document.getElementById("student-scores");
    if (ss && s.student) drawScores(ss, s.student.candidates, R.models[1] + " scores (same state)");
    drawText(s);
    drawSimilarity(s);
    var act = s.action === null ? "STOP" : G.viewpoints[s.action];
    document.getElementById("status").textContent = "at " + G.viewpoints[s.position] + " → " + act +
      " (P(stop) " + fmt(s.stop_p) + ")" + (s.student ? "; " + R.models[1] + " would pick " +
      (s.student.action === null ? "STOP" : G.viewpoints[s.student.action]) : "");
    return k;
  }

  function fromHash() {
    var m = /step=(\d+)/.exec(window.location.hash || "");
    return m ? parseInt(m[1], 10) : 0;
  }

  window.qadSetStep = setStep;
  window.qadRecord = R;
  var slider = document.getElementById("slider");
  slider.max = Math.max(0, STEPS.length - 1);
  slider.addEventListener("input", function () { setStep(slider.value); });
  document.getElementById("prev").addEventListener("click", function () { setStep(Number(slider.value) - 1); });
  document.getElementById("next").addEventListener("click", function () { setStep(Number(slider.value) + 1); });
  window.addEventListener("hashchange", function () { setStep(fromHash()); });
  document.addEventListener("keydown", function (e) {
    if (e.key === "ArrowLeft") setStep(Number(slider.value) - 1);
    if (e.key === "ArrowRight") setStep(Number(slider.value) + 1);
  });
  var end = R.trajectory.map(function (n) { return G.viewpoints[n]; });
  document.getElementById("summary").textContent = "route: " + end.join(" → ") +
    (R.goals.length ? " · goal(s): " + R.goals.map(function (n) { return G.viewpoints[n]; }).join(", ") : "");
  if (STEPS.length) setStep(fromHash());
  document.body.setAttribute("data-rendered", "1");
})();
"""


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
<style>{CSS}</style>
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
<script>{SCRIPT}</script>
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
