"""Params, GFLOPs and latency of one decision step under the paper's protocol.

Protocol: one step = panorama encoding + ``navigate`` (the instruction is encoded once per episode and
is not part of the step), instruction length 44, 3 candidate nodes (3 candidate tokens + 33 other
views = 36 panorama tokens), 6 visited nodes (N = 1 [STOP] + 6 visited + 3 frontier). GFLOPs at batch 8:
thop counts multiply-accumulates of its known modules (Linear, LayerNorm, ...; not ``torch.matmul``),
reported as FLOPs = 2 x MACs; ``torch.utils.flop_counter.FlopCounterMode`` counts every matmul
(attention products included) as 2 x MACs. Latency: batch 1, FP32, after warm-up, median over repeats.

Backends: ``torch`` (eager) always; ``onnxruntime`` adds, per preset, the exported graphs
(``qad.export.onnx``, CPUExecutionProvider, same thread count) in FP32 and after dynamic INT8
quantisation, driven through ``OnnxNavigator`` on the same protocol inputs and timed in the same
interleaved rounds as torch eager.
"""

from __future__ import annotations

import copy
import statistics
import time
import warnings
from pathlib import Path
from typing import Any

import torch

from ..errors import ConfigError
from ..models.navigator import Navigator
from ..models.protocol import PANO_VIEWS, ProtocolInputs, make_protocol_inputs


class DecisionStep(torch.nn.Module):
    """Panorama encoding + ``navigate`` as one module over the protocol tensors (for thop/timing)."""

    def __init__(self, model: Navigator, inputs: ProtocolInputs):
        super().__init__()
        self.model = model
        self.inputs = inputs

    def forward(self, txt_embeds, view_feats):
        x = self.inputs
        view_embeds = self.model.encode_panorama(view_feats, x.view_loc, x.nav_types, x.view_mask)
        return self.model.navigate(x.nav_inputs(txt_embeds, view_embeds)).fused_logits


def parameter_counts(model: Navigator) -> dict:
    """Total parameters, without the word-embedding table, and per part (text / panorama / navigation)."""
    total = sum(p.numel() for p in model.parameters())
    text = sum(p.numel() for p in model.text.parameters())
    pano = sum(p.numel() for p in model.pano.parameters())
    return {
        "params": total,
        "params_no_embed": total - model.text.word_embeddings.weight.numel(),
        "params_text": text,
        "params_pano": pano,
        "params_nav": total - text - pano,
    }


def _step_module(model: Navigator, batch: int) -> tuple[DecisionStep, tuple]:
    inputs = _inputs_to(make_protocol_inputs(model.config, batch), next(model.parameters()).device)
    with torch.no_grad():
        txt_embeds = model.encode_text(inputs.txt_ids, inputs.txt_mask)
    return DecisionStep(model, inputs), (txt_embeds, inputs.view_feats)


def thop_gflops(model: Navigator, batch: int = 8) -> float:
    """thop MACs of one step x 2 / 1e9 (thop hooks a private copy: the model is left untouched)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # thop's own use of distutils
        import thop

        step, args = _step_module(copy.deepcopy(model), batch)
        with torch.no_grad():
            macs, _ = thop.profile(step, inputs=args, verbose=False)
    return 2.0 * float(macs) / 1e9


def flopcounter_gflops(model: Navigator, batch: int = 8) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    step, args = _step_module(model, batch)
    counter = FlopCounterMode(display=False)
    with counter:  # grad mode on: the module tracker of FlopCounterMode hooks autograd
        step(*args)
    return counter.get_total_flops() / 1e9


CLOCKS = {"wall": time.perf_counter, "cpu": time.thread_time}


def step_latencies_ms(models: dict, repeats: int = 50, warmup: int = 10, chunk: int = 5, clock: str = "wall") -> dict:
    """``{key: (median, min)}`` time (ms) of one step at batch 1 for ``{key: Navigator or OnnxNavigator}``.

    After ``warmup`` untimed steps each, the models take turns in rounds of one untimed and ``chunk``
    timed steps, so that background load on the machine falls on all of them alike. ``clock``: "wall"
    (elapsed time) or "cpu" (CPU time of the calling thread: all the work at 1 thread, and blind to
    time spent waiting for a core another process holds).
    """
    clock_fn = CLOCKS[clock]
    steps = {name: _step_module(model, 1) for name, model in models.items()}
    cuda = any(args[1].is_cuda for _, args in steps.values() if torch.is_tensor(args[1]))

    def now():  # CUDA runs asynchronously: a step's time ends when the device is done
        if cuda:
            torch.cuda.synchronize()
        return clock_fn()

    times: dict[str, list[float]] = {name: [] for name in models}
    with torch.no_grad():
        for step, args in steps.values():
            for _ in range(warmup):
                step(*args)
        while any(len(t) < repeats for t in times.values()):
            for name, (step, args) in steps.items():
                step(*args)
                for _ in range(min(chunk, repeats - len(times[name]))):
                    start = now()
                    step(*args)
                    times[name].append(now() - start)
    return {name: (1000.0 * statistics.median(t), 1000.0 * min(t)) for name, t in times.items()}


BACKENDS = ("torch", "onnxruntime")


def _onnx_navigators(models: dict, directory, threads: int) -> dict:
    """``{(name, variant): OnnxNavigator}``: each model exported to ``directory`` (FP32) and quantised."""
    from ..export.onnx import OnnxNavigator, export_onnx, quantize_int8

    navigators = {}
    for i, (name, model) in enumerate(models.items()):
        fp32 = export_onnx(model, Path(directory) / f"model{i}", threads=threads)
        navigators[name, "onnxruntime"] = OnnxNavigator(fp32, threads=threads)
        navigators[name, "onnxruntime-int8"] = OnnxNavigator(quantize_int8(fp32), threads=threads)
    return navigators


def _check_options(threads: int, backend: str, clock: str, device: str) -> None:
    """ConfigError for an unknown backend or clock, a CPU clock over threads, a missing CUDA device, or a device
    other than the CPU with another backend or clock than torch and wall."""
    if backend not in BACKENDS:
        raise ConfigError(f"backend {backend!r}: choose from {', '.join(BACKENDS)}")
    if clock not in CLOCKS or (clock == "cpu" and threads != 1):
        raise ConfigError(f"clock {clock!r}: choose wall, or cpu with 1 thread (it sees the calling thread only)")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: no CUDA device is available")
    if device != "cpu" and (backend != "torch" or clock != "wall"):
        raise ConfigError(f"--device {device}: the torch backend and the wall clock only")


def _protocol(threads: int, repeats: int, warmup: int, backend: str, clock: str, device: str) -> dict[str, Any]:
    """What ``benchmark`` measures and how: the step, the input sizes, the FLOP rules, the timing settings."""
    return {
        "step": "panorama encoding + navigate (instruction encoded once per episode, excluded)",
        "gflops_batch": 8,
        "txt_len": 44,
        "n_candidates": 3,
        "n_visited": 6,
        "panorama_tokens": PANO_VIEWS,
        "map_nodes": 1 + 6 + 3,
        "gflops_rule": "thop: 2 x MACs of hooked modules (no matmul); "
        "flopcounter: FlopCounterMode total (every matmul, 2 x MACs)",
        "latency_batch": 1,
        "dtype": "float32",
        "threads": threads,
        "repeats": repeats,
        "warmup": warmup,
        "latency_order": "presets take turns (rounds of 1 untimed + 5 timed steps)",
        "clock": clock,
        "torch": torch.__version__,
        "weights": "random (text_init=False)",
        "backend": backend,
        "device": device,
        **({"gpu": torch.cuda.get_device_name(device)} if device.startswith("cuda") else {}),
    }


def _size_models(presets: list[str], configs, device: str, rows: dict) -> dict:
    """Each preset's model (random weights, seed 0, eval mode on ``device``); ``rows`` gains its interaction,
    parameter counts and GFLOPs."""
    from ..models.config import get_config

    models = {}
    for name in presets:
        config = (configs or {}).get(name) or get_config(name)
        torch.manual_seed(0)
        models[name] = model = Navigator(config.replace(text_init=False)).to(device).eval()
        rows[name] = {
            "interaction": config.interaction,
            **parameter_counts(model),
            "gflops": thop_gflops(model),
            "gflops_flopcounter": flopcounter_gflops(model),
        }
    return models


def _time_models(models: dict, result: dict, backend: str, threads: int, repeats: int, warmup: int, clock: str):
    """Time every model (and with onnxruntime its FP32 and INT8 exports) into ``result``'s rows."""
    import tempfile

    timed = {(name, "torch"): model for name, model in models.items()}
    with tempfile.TemporaryDirectory(prefix="qad-bench-onnx-") as directory:
        if backend == "onnxruntime":
            import onnxruntime

            result["protocol"].update(
                onnxruntime=onnxruntime.__version__,
                int8="onnxruntime.quantization.quantize_dynamic, QInt8 weights per tensor, every graph",
            )
            timed.update(_onnx_navigators(models, directory, threads))
        latencies = step_latencies_ms(timed, repeats=repeats, warmup=warmup, clock=clock)
    for (name, variant), (median, fastest) in latencies.items():
        row = {"latency_ms": median, "steps_per_s": 1000.0 / median, "latency_min_ms": fastest}
        if variant == "torch":
            result["models"][name].update(row)
        if backend == "onnxruntime":
            eager = latencies[name, "torch"]
            row.update(speedup=eager[0] / median, speedup_min=eager[1] / fastest)
            result.setdefault("backends", {}).setdefault(name, {})[variant] = row


def benchmark(
    presets: list[str],
    threads: int = 2,
    repeats: int = 50,
    warmup: int = 10,
    configs=None,
    backend: str = "torch",
    clock: str = "wall",
    device: str = "cpu",
) -> dict:
    """Measure each preset (or ``configs[name]``, a NavigatorConfig) with random weights.

    Returns ``{"protocol": {...}, "models": {name: {params, params_no_embed, gflops, gflops_flopcounter,
    latency_ms (median), steps_per_s, latency_min_ms, ...}}}`` (torch eager). With ``backend="onnxruntime"``
    also ``"backends": {name: {"torch" | "onnxruntime" | "onnxruntime-int8": {latency_ms, latency_min_ms,
    steps_per_s, speedup, speedup_min}}}``, speedups relative to torch eager (median and min latency).
    ``clock="cpu"`` (threads must be 1) times the calling thread's CPU time instead of wall time.
    """
    _check_options(threads, backend, clock, device)
    torch.set_num_threads(threads)
    result: dict[str, Any] = {"protocol": _protocol(threads, repeats, warmup, backend, clock, device), "models": {}}
    models = _size_models(presets, configs, device, result["models"])
    _time_models(models, result, backend, threads, repeats, warmup, clock)
    return result


def markdown_table(result: dict) -> str:
    rows = [
        "| preset | interaction | Params (M) | Params w/o word emb. (M) | GFLOPs thop (2xMACs) "
        "| GFLOPs FlopCounter | latency b=1 median (min) ms | steps/s |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in result["models"].items():
        rows.append(
            f"| {name} | {r['interaction']} | {r['params'] / 1e6:.2f} | {r['params_no_embed'] / 1e6:.2f} "
            f"| {r['gflops']:.2f} | {r['gflops_flopcounter']:.2f} "
            f"| {r['latency_ms']:.1f} ({r['latency_min_ms']:.1f}) | {r['steps_per_s']:.1f} |"
        )
    return "\n".join(rows)


def backend_table(result: dict) -> str:
    """Torch eager, onnxruntime FP32 and INT8 side by side (results of ``backend="onnxruntime"``)."""
    rows = [
        "| preset | backend | latency b=1 median (min) ms | steps/s | x torch eager: median (min) |",
        "|---|---|---:|---:|---:|",
    ]
    for name, variants in result.get("backends", {}).items():
        for variant, r in variants.items():
            rows.append(
                f"| {name} | {variant} | {r['latency_ms']:.1f} ({r['latency_min_ms']:.1f}) "
                f"| {r['steps_per_s']:.1f} | {r['speedup']:.2f} ({r['speedup_min']:.2f}) |"
            )
    return "\n".join(rows)


# ---- the field's reading: raw thop MACs per module, with and without the text encoder --------------------------

# Navigator modules (dotted paths) -> module of the per-module table (the slots and [STOP] vectors do no MACs)
MODULE_GROUPS = {
    "text": ("text",),
    "panorama": ("pano",),
    "tokens": ("local_tokens", "global_tokens"),
    "nqg": ("interaction.generator",),
    "iqa": ("interaction.aligner",),
    "cross": (  # dense
        "interaction.local_layers",
        "interaction.global_layers",
        "interaction.local_out_norm",
        "interaction.global_out_norm",
        "interaction.graph_bias",
    ),
    "heads": ("interaction.readout", "fusion", "grounding"),
}
MAP_SIZES = (6, 30, 90)


class EpisodeStep(torch.nn.Module):
    """Instruction encoding + panorama encoding + ``navigate``: one step with the text encoder counted in, as
    the field's thop figures count a whole forward."""

    def __init__(self, model: Navigator, inputs: ProtocolInputs):
        super().__init__()
        self.model = model
        self.inputs = inputs

    def forward(self, txt_ids, view_feats):
        x = self.inputs
        txt_embeds = self.model.encode_text(txt_ids, x.txt_mask)
        view_embeds = self.model.encode_panorama(view_feats, x.view_loc, x.nav_types, x.view_mask)
        return self.model.navigate(x.nav_inputs(txt_embeds, view_embeds)).fused_logits


def _inputs_to(inputs: ProtocolInputs, device) -> ProtocolInputs:
    import dataclasses

    return dataclasses.replace(
        inputs, **{f.name: getattr(inputs, f.name).to(device) for f in dataclasses.fields(inputs)}
    )


def module_macs(model: Navigator, batch: int = 8, n_visited: int = 6, device: str = "cpu") -> dict:
    """Raw thop MACs (not doubled) of one step with the text encoder, per ``MODULE_GROUPS`` module, and the
    totals with (``total``) and without (``total_no_text``) it; a private copy of the model is hooked."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import thop

        net = copy.deepcopy(model).to(device).eval()
        inputs = _inputs_to(make_protocol_inputs(net.config, batch, n_visited=n_visited), device)
        with torch.no_grad():
            total, _, layers = thop.profile(
                EpisodeStep(net, inputs), inputs=(inputs.txt_ids, inputs.view_feats), verbose=False, ret_layer_info=True
            )

    def macs(path: str) -> float:  # thop's layer info: name -> (ops, params, children)
        node: tuple = (0.0, 0, layers["model"][2])
        for name in path.split("."):
            if name not in node[2]:
                return 0.0
            node = node[2][name]
        return float(node[0])

    out = {group: sum(macs(path) for path in paths) for group, paths in MODULE_GROUPS.items()}
    out["other"] = float(total) - sum(out.values())
    out.update(total=float(total), total_no_text=float(total) - out["text"])
    return out


def field_report(presets: list[str], configs=None, batch: int = 8, map_sizes=MAP_SIZES, device: str = "cpu") -> dict:
    """``{"modules": {name: module_macs at 6 visited nodes}, "scaling": {name: {n_visited: total_no_text}},
    "params": {name: parameter_counts}}``: raw thop MACs at ``batch`` (divide by it for one episode's step)."""
    from ..models.config import get_config

    report: dict[str, Any] = {
        "batch": batch,
        "rule": "thop MACs, not doubled (the figure VLN papers print as GFLOPs)",
        "modules": {},
        "scaling": {},
        "params": {},
    }
    for name in presets:
        config = (configs or {}).get(name) or get_config(name)
        torch.manual_seed(0)
        model = Navigator(config.replace(text_init=False)).eval()
        report["params"][name] = parameter_counts(model)
        report["modules"][name] = module_macs(model, batch, device=device)
        report["scaling"][name] = {
            n: module_macs(model, batch, n_visited=n, device=device)["total_no_text"] for n in map_sizes
        }
    return report


def field_tables(report: dict) -> str:
    """The per-module and the map-size tables of ``field_report`` (GMACs)."""
    b, groups = report["batch"], [g for g in MODULE_GROUPS if g != "text"]
    head = " | ".join(groups)
    rows = [
        f"Raw thop GMACs of one step at batch {b} ({report['rule']}); per episode: divide by {b}.",
        "",
        f"| preset | Params (M) | with text | without text | text | {head} |",
        "|---|---:|---:|---:|---:|" + "---:|" * len(groups),
    ]
    for name, m in report["modules"].items():
        cells = " | ".join(f"{m[g] / 1e9:.2f}" for g in groups)
        rows.append(
            f"| {name} | {report['params'][name]['params'] / 1e6:.2f} | {m['total'] / 1e9:.2f} "
            f"| {m['total_no_text'] / 1e9:.2f} | {m['text'] / 1e9:.2f} | {cells} |"
        )
    sizes = list(next(iter(report["scaling"].values())))
    rows += [
        "",
        f"Map size (visited nodes; + 1 [STOP] + 3 frontier): GMACs without text at batch {b}",
        "",
        "| preset | " + " | ".join(str(n) for n in sizes) + " |",
        "|---|" + "---:|" * len(sizes),
    ]
    for name, by_size in report["scaling"].items():
        rows.append(f"| {name} | " + " | ".join(f"{by_size[n] / 1e9:.2f}" for n in sizes) + " |")
    return "\n".join(rows)


def ratio_lines(result: dict) -> list[str]:
    """The paper's targets as ratios, for whichever of teacher/student/dense were measured."""
    m = result["models"]

    def speedup(fast, slow):
        return (
            f"steps/s x{m[fast]['steps_per_s'] / m[slow]['steps_per_s']:.2f} "
            f"(min latency x{m[slow]['latency_min_ms'] / m[fast]['latency_min_ms']:.2f})"
        )

    lines = []
    for student, teacher in (("student", "teacher"), ("student-small", "teacher-small")):
        if student in m and teacher in m:
            s, t = m[student], m[teacher]
            lines.append(
                f"{student}/{teacher}: params {s['params'] / t['params']:.1%}, "
                f"w/o word emb. {s['params_no_embed'] / t['params_no_embed']:.1%}; "
                f"{speedup(student, teacher)}"
            )
    for name in ("student", "teacher"):
        if name in m and "dense" in m:
            lines.append(f"{name}/dense: {speedup(name, 'dense')}")
    return lines
