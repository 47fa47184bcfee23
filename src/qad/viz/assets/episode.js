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
