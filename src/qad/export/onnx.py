"""The per-step policy as ONNX graphs, an onnxruntime navigator, and dynamic INT8 quantisation.

An export is a folder of three graphs and a JSON sidecar::

    text.onnx        txt_ids [B,L] int64, txt_mask [B,L] bool -> txt_embeds [B,L,d]     (once per episode)
    panorama.onnx    view_feats [B,V,D], view_loc [B,V,7], nav_types [B,V] int64, view_mask [B,V] bool
                     -> view_embeds [B,V,d]
    navigate.onnx    the 13 ``NavInputs`` fields (same names) -> global_logits, local_logits, fused_logits,
                     fused_mask, local_mask, obj_logits, obj_mask (+ q_local, q_global, state if the
                     variant has them)
    onnx_export.json format, precision (fp32 / int8), opset, exporter, config, per graph: file, inputs,
                     outputs, dynamic axes

The map update sits between ``encode_panorama`` and ``navigate`` on the agent's side (``TopoMap``), so
each method is its own graph; axes B (batch), L (words), V (panorama tokens), N (map nodes) are dynamic.

Exporter: ``torch.onnx.export(..., dynamo=False)`` (TorchScript tracing). The dynamo-based default of
torch 2.13 needs the ``onnxscript`` package, which qad does not depend on; the traced graphs are
checked against PyTorch on inputs of other shapes before an export is written, and they have no
data-dependent control flow (masks are additive biases, fusion is gather/scatter).
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import os
import shutil
import warnings
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError, DataError
from ..models.config import NavigatorConfig
from ..models.navigator import Navigator, NavInputs, NavOutputs
from ..models.protocol import make_protocol_inputs
from ..paths import atomic_write_text, file_sha256, loads_json, remove_dead_temporaries

SIDECAR = "onnx_export.json"
FORMAT = "qad-onnx"
OPSET = 17  # LayerNormalization is a single op from 17 on; ScatterElements(add) needs >= 16
GRAPHS = ("text", "panorama", "navigate")
TEXT_INPUTS = ("txt_ids", "txt_mask")
PANORAMA_INPUTS = ("view_feats", "view_loc", "nav_types", "view_mask")
NAV_INPUTS = tuple(f.name for f in fields(NavInputs))
NAV_OUTPUTS = (
    "global_logits",
    "local_logits",
    "fused_logits",
    "fused_mask",
    "local_mask",
    "obj_logits",
    "obj_mask",
    "q_local",
    "q_global",
    "state",
)
CHECK_TOLERANCE = 1e-4

# tensor name -> {axis: name}; every other axis (feature widths, query slots) is fixed by the config
AXES = {
    "txt_ids": "BL",
    "txt_mask": "BL",
    "txt_embeds": "BL",
    "view_feats": "BV",
    "view_loc": "BV",
    "nav_types": "BV",
    "view_mask": "BV",
    "view_embeds": "BV",
    "local_pos": "BV",
    "cand_gmap_idx": "BV",
    "gmap_embeds": "BN",
    "gmap_mask": "BN",
    "gmap_visited": "BN",
    "gmap_step_ids": "BN",
    "gmap_pos": "BN",
    "gmap_dists": "BNN",
    "global_logits": "BN",
    "fused_logits": "BN",
    "fused_mask": "BN",
    "local_logits": "BW",
    "local_mask": "BW",
    "obj_logits": "BV",
    "obj_mask": "BV",
    "q_local": "B",
    "q_global": "B",
    "state": "B",
}
AXIS_NAMES = {"B": "batch", "L": "words", "V": "views", "N": "nodes", "W": "stop_plus_views"}


def _dynamic_axes(names) -> dict:
    return {n: {i: AXIS_NAMES[a] for i, a in enumerate(AXES[n])} for n in names}


class _Method(nn.Module):
    """One method of the navigator as the ``forward`` of a module, for tracing."""

    def __init__(self, model: Navigator):
        super().__init__()
        self.model = model


class _Text(_Method):
    def forward(self, txt_ids, txt_mask):
        return self.model.encode_text(txt_ids, txt_mask)


class _Panorama(_Method):
    def forward(self, view_feats, view_loc, nav_types, view_mask):
        return self.model.encode_panorama(view_feats, view_loc, nav_types, view_mask)


class _Navigate(_Method):
    def __init__(self, model: Navigator, outputs: tuple[str, ...]):
        super().__init__(model)
        self.outputs = outputs

    def forward(self, *tensors):
        out = self.model.navigate(NavInputs(*tensors))
        return tuple(getattr(out, name) for name in self.outputs)


def _example_inputs(config: NavigatorConfig, batch: int, txt_len: int, n_cand: int, n_visited: int, seed: int):
    """Protocol-style text and panorama inputs with a padded instruction in row 0 (the mask path is traced)."""
    x = make_protocol_inputs(config, batch, txt_len=txt_len, n_cand=n_cand, n_visited=n_visited, seed=seed)
    x.txt_mask[0, txt_len // 2 :] = False
    return x


def _all_inputs(model: Navigator, x) -> dict[str, torch.Tensor]:
    with torch.no_grad():
        txt_embeds = model.encode_text(x.txt_ids, x.txt_mask)
        view_embeds = model.encode_panorama(x.view_feats, x.view_loc, x.nav_types, x.view_mask)
    nav = x.nav_inputs(txt_embeds, view_embeds)
    return {
        "txt_ids": x.txt_ids,
        "txt_mask": x.txt_mask,
        "view_feats": x.view_feats,
        "view_loc": x.view_loc,
        **{name: getattr(nav, name) for name in NAV_INPUTS},
    }


def _write_graph(module: nn.Module, args: tuple, path: Path, inputs, outputs, opset: int) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TracerWarnings on shape checks, the TorchScript deprecation notice
        torch.onnx.export(
            module.eval(),
            args,
            str(path),
            dynamo=False,
            input_names=list(inputs),
            output_names=list(outputs),
            dynamic_axes=_dynamic_axes([*inputs, *outputs]),
            opset_version=opset,
            do_constant_folding=True,
        )


def _graph_inputs(path: Path) -> list[str]:
    import onnx

    return [i.name for i in onnx.load(str(path), load_external_data=False).graph.input]


def _check_export(model: Navigator, directory: Path, threads: int | None) -> float:
    """Largest |onnxruntime - PyTorch| over every output, on inputs of shapes the trace did not see."""
    onnx_nav = OnnxNavigator(directory, threads=threads)
    x = _example_inputs(model.config, batch=3, txt_len=19, n_cand=5, n_visited=2, seed=1)
    x.view_mask[1, 30:] = False
    x.gmap_dists[2, 1, 2] = float("inf")
    feeds = _all_inputs(model, x)
    worst = 0.0

    def compare(name, ref, got):
        nonlocal worst
        if ref.shape != got.shape:
            raise DataError(directory, f"exported {name} has shape {list(got.shape)}, PyTorch {list(ref.shape)}")
        worst = max(worst, float((ref.float() - got.float()).abs().max()) if ref.numel() else 0.0)

    with torch.no_grad():
        compare("txt_embeds", feeds["txt_embeds"], onnx_nav.encode_text(x.txt_ids, x.txt_mask))
        compare(
            "view_embeds",
            feeds["view_embeds"],
            onnx_nav.encode_panorama(x.view_feats, x.view_loc, x.nav_types, x.view_mask),
        )
        nav = NavInputs(**{name: feeds[name] for name in NAV_INPUTS})
        ref, got = model.navigate(nav), onnx_nav.navigate(nav)
        for name in onnx_nav.nav_outputs:
            compare(name, getattr(ref, name), getattr(got, name))
    if worst > CHECK_TOLERANCE:
        raise DataError(directory, f"exported graphs differ from PyTorch by {worst:.2e} (> {CHECK_TOLERANCE})")
    return worst


def _check_target(out: Path) -> None:
    """An output folder may be new, empty or a previous export (which is replaced), nothing else."""
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / SIDECAR).exists())):
        raise ConfigError(f"{out}: exists and is not a qad ONNX export; choose another output folder")


def _replace_dir(tmp: Path, out: Path) -> None:
    """Move the finished export ``tmp`` to ``out``."""
    try:
        _check_target(out)
    except ConfigError:
        shutil.rmtree(tmp)
        raise
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)


def _tmp_dir(out: Path) -> Path:
    """A fresh sibling folder of ``out`` to write into (checked first, so that no work is wasted)."""
    _check_target(out)
    remove_dead_temporaries(out)  # a killed export's .NAME.tmpPID (SIGKILL runs no cleanup), this process's own too
    tmp = out.parent / f".{out.name}.tmp{os.getpid()}"
    tmp.mkdir(parents=True)
    return tmp


def export_onnx(
    model: Navigator,
    out_dir: str | os.PathLike,
    opset: int = OPSET,
    source: str | None = None,
    threads: int | None = None,
    source_sha256: str | None = None,
) -> Path:
    """Write ``model``'s three graphs and the sidecar to the folder ``out_dir`` (atomically) and return it.

    The graphs are checked against PyTorch on inputs of other shapes (DataError beyond 1e-4).
    ``source`` (e.g. the checkpoint folder) and ``source_sha256`` (its weights' digest, what
    ``OnnxNavigator.check_source`` compares) are recorded in the sidecar. The model is left as it was
    (a model off the CPU is exported from a CPU copy).
    """
    if opset < 16:
        raise ConfigError(f"opset {opset}: the navigator needs ONNX opset >= 16 (ScatterElements with add)")
    out = Path(out_dir)
    tmp = _tmp_dir(out)
    was_training = model.training
    try:
        on_cpu = all(p.device.type == "cpu" for p in model.parameters())
        cpu_model = (model if on_cpu else copy.deepcopy(model).to("cpu")).eval()
        x = _example_inputs(cpu_model.config, batch=2, txt_len=44, n_cand=3, n_visited=6, seed=0)
        feeds = _all_inputs(cpu_model, x)
        with torch.no_grad():
            probe = cpu_model.navigate(NavInputs(**{name: feeds[name] for name in NAV_INPUTS}))
        nav_outputs = tuple(name for name in NAV_OUTPUTS if getattr(probe, name) is not None)
        specs = {
            "text": (_Text(cpu_model), TEXT_INPUTS, ("txt_embeds",)),
            "panorama": (_Panorama(cpu_model), PANORAMA_INPUTS, ("view_embeds",)),
            "navigate": (_Navigate(cpu_model, nav_outputs), NAV_INPUTS, nav_outputs),
        }
        meta: dict[str, Any] = {
            "format": FORMAT,
            "precision": "fp32",
            "opset": opset,
            "exporter": f"torch.onnx.export(dynamo=False) (TorchScript), torch {torch.__version__}",
            "source": source,
            **({"source_sha256": source_sha256} if source_sha256 else {}),
            "config": cpu_model.config.to_dict(),
            "graphs": {},
        }
        for name, (module, inputs, outputs) in specs.items():
            _write_graph(module, tuple(feeds[n] for n in inputs), tmp / f"{name}.onnx", inputs, outputs, opset)
            used = _graph_inputs(tmp / f"{name}.onnx")  # the exporter drops inputs a variant never reads
            meta["graphs"][name] = {
                "file": f"{name}.onnx",
                "inputs": used,
                "outputs": list(outputs),
                "dynamic_axes": _dynamic_axes([*used, *outputs]),
                "sha256": file_sha256(tmp / f"{name}.onnx"),  # checked where it is loaded (OnnxNavigator)
            }
        atomic_write_text(tmp / SIDECAR, json.dumps(meta, indent=1) + "\n")
        meta["max_abs_diff"] = _check_export(cpu_model, tmp, threads)
        atomic_write_text(tmp / SIDECAR, json.dumps(meta, indent=1) + "\n")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        model.train(was_training)
    _replace_dir(tmp, out)
    return out


def read_sidecar(directory: str | os.PathLike) -> dict:
    """The sidecar of an export folder (or the sidecar file itself); DataError if missing or malformed."""
    path = Path(directory)
    if path.name != SIDECAR and path.exists() and not path.is_dir():
        raise DataError(path, f"a file, not a qad ONNX export folder (one holding {SIDECAR}; see `qad export onnx`)")
    path = path if path.name == SIDECAR else path / SIDECAR
    try:
        meta = loads_json(path.read_text(encoding="utf-8"))  # a key given twice is refused, not the last kept
    except FileNotFoundError:
        raise DataError(path, "not found: not a qad ONNX export folder (see `qad export onnx`)") from None
    except json.JSONDecodeError as exc:
        raise DataError(path, f"not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DataError(path, f"format is not {FORMAT!r}")
    missing = [g for g in GRAPHS if g not in meta.get("graphs", {})]
    if missing:
        raise DataError(path, f"no entry for graph(s) {', '.join(missing)}", record="graphs")
    return meta


def _session(path: Path, threads: int | None):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.inter_op_num_threads = 1
    if threads:
        opts.intra_op_num_threads = threads
    if not path.exists():
        raise DataError(path, "graph file not found")
    try:
        return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own, unexported, exception types
        raise DataError(path, f"onnxruntime cannot load it: {exc}") from None


def _numpy(t: torch.Tensor) -> np.ndarray:
    if t.requires_grad or t.device.type != "cpu":
        t = t.detach().cpu()
    a = t.numpy()
    return a if a.flags.c_contiguous else np.ascontiguousarray(a)


def _check_graph_digest(path: Path, want) -> None:
    """A graph file of an export has the sha256 its sidecar records (an export older than the digests has none)."""
    if want is None or not path.is_file():
        return  # no digest recorded, or no file: _session names it
    if not isinstance(want, str):
        raise DataError(path.parent / SIDECAR, f"the sha256 of {path.name} is not a digest (a damaged record)")
    got = file_sha256(path)
    if got != want:
        raise DataError(
            path,
            f"changed since it was exported (sha256 {got[:12]}, {SIDECAR} records {want[:12]}): a graph of another "
            "export, or a damaged one, is not loaded; export the run again",
        )


class OnnxNavigator:
    """onnxruntime (CPUExecutionProvider) sessions of an export folder behind ``Navigator``'s interface.

    ``encode_text``, ``encode_panorama`` and ``navigate`` take and return CPU torch tensors of the same
    shapes as ``Navigator``'s (``NavOutputs`` without attentions); ``config`` is the exported
    ``NavigatorConfig``, ``precision`` "fp32" or "int8". ``parameters()`` yields one empty CPU
    tensor, the device ``rollout`` places its inputs on; ``eval()`` / ``train(False)`` are no-ops, so
    ``rollout`` and ``evaluate_split`` drive it unchanged. Loads fp32 and ``quantize_int8`` folders alike.
    """

    training = False

    def __init__(self, path: str | os.PathLike, threads: int | None = None):
        self.meta = read_sidecar(path)
        self.directory = Path(path).parent if Path(path).name == SIDECAR else Path(path)
        self.config = NavigatorConfig.from_dict(self.meta["config"], source=str(self.directory / SIDECAR))
        self.precision = self.meta["precision"]
        graphs = self.meta["graphs"]
        for g in GRAPHS:  # before, a graph file of another export was loaded (a swapped one: a KeyError traceback)
            _check_graph_digest(self.directory / graphs[g]["file"], graphs[g].get("sha256"))
        self.sessions = {g: _session(self.directory / graphs[g]["file"], threads) for g in GRAPHS}
        self.inputs = {g: tuple(i.name for i in s.get_inputs()) for g, s in self.sessions.items()}
        for g in GRAPHS:  # an export older than the digests: the graph's inputs are at least the recorded ones
            if set(self.inputs[g]) != set(graphs[g].get("inputs", self.inputs[g])):
                raise DataError(
                    self.directory / graphs[g]["file"],
                    f"a graph of inputs {', '.join(self.inputs[g])}, not the {g} graph {SIDECAR} records: a file of "
                    "another graph or export",
                )
        self.nav_outputs = tuple(graphs["navigate"]["outputs"])

    def check_source(self, checkpoint: str | os.PathLike) -> str | None:
        """That this export is of the weights in the checkpoint folder ``checkpoint`` (ConfigError otherwise: its
        predictions would be reported as that run's); a note when it cannot be told (an export older than
        ``source_sha256`` whose config is the checkpoint's), else None."""
        checkpoint = Path(checkpoint)
        want, where = self.meta.get("source_sha256"), f"--onnx {self.directory}"
        if NavigatorConfig.from_json_file(checkpoint / "config.json").to_dict() != self.config.to_dict():
            # the weights' digest may match while the sidecar's config was edited: its graphs then fail mid-rollout
            raise ConfigError(f"{where}: an export of another model config than {checkpoint}'s: name its own run")
        if isinstance(want, str):
            got = file_sha256(checkpoint / "model.safetensors")
            if got != want:
                raise ConfigError(
                    f"{where}: an export of other weights ({self.meta.get('source')}, sha256 {want[:12]}) than "
                    f"{checkpoint} (sha256 {got[:12]}): export this run (`qad export onnx --run`) or name its own"
                )
            if any("sha256" not in self.meta["graphs"][g] for g in GRAPHS):  # a graph of another export is read
                return f"{where}: records no digest of its graph files (older qad): not checked to be its own"
            return None
        return f"{where}: records no digest of the weights it came from (older qad): not checked to be {checkpoint}'s"

    def parameters(self):
        yield torch.empty(0)

    def eval(self) -> "OnnxNavigator":
        return self

    def train(self, mode: bool = True) -> "OnnxNavigator":
        if mode:
            raise ConfigError(f"{self.directory}: an ONNX navigator cannot be trained")
        return self

    def _run(self, graph: str, feeds: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        out = self.sessions[graph].run(None, {name: _numpy(feeds[name]) for name in self.inputs[graph]})
        return [torch.from_numpy(a) for a in out]

    def encode_text(self, txt_ids, txt_mask):
        """``[B,L] long, [B,L] bool -> [B,L,d]``."""
        return self._run("text", {"txt_ids": txt_ids, "txt_mask": txt_mask})[0]

    def encode_panorama(self, view_feats, view_loc, nav_types, view_mask):
        """``[B,V,D], [B,V,7], [B,V] long, [B,V] bool -> [B,V,d]``."""
        return self._run(
            "panorama", {"view_feats": view_feats, "view_loc": view_loc, "nav_types": nav_types, "view_mask": view_mask}
        )[0]

    def navigate(self, x: NavInputs, return_attentions: bool = False) -> NavOutputs:
        if return_attentions:
            raise ConfigError(f"{self.directory}: attention maps are not part of an ONNX export")
        outputs = dict(zip(self.nav_outputs, self._run("navigate", {n: getattr(x, n) for n in NAV_INPUTS})))
        values: dict[str, Any] = {name: outputs.get(name) for name in NAV_OUTPUTS}
        return NavOutputs(**values, attentions=None)


@contextlib.contextmanager
def _root_log_level(level: int):
    root = logging.getLogger()
    before = root.level
    root.setLevel(level)
    try:
        yield
    finally:
        root.setLevel(before)


def default_int8_dir(onnx_dir: str | os.PathLike) -> Path:
    onnx_dir = Path(onnx_dir)
    return onnx_dir.with_name(onnx_dir.name + "_int8")


def quantize_int8(onnx_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None) -> Path:
    """Dynamic INT8 quantisation (``quantize_dynamic``, signed int8 weights, per tensor) of every graph.

    MatMul weights become int8 with activations quantised per call; the word table (Gather) is stored
    in int8. Writes ``out_dir`` (default ``<onnx_dir>_int8``) atomically with a sidecar of precision
    ``int8`` and returns it. (onnxruntime's suggested pre-processing, ``quant_pre_process``, gave no
    measurable speed-up on these graphs, so it is skipped and its reminder silenced.)
    """
    from onnxruntime.quantization import QuantType, quantize_dynamic

    meta = read_sidecar(onnx_dir)
    if meta["precision"] != "fp32":
        raise ConfigError(f"{onnx_dir}: already {meta['precision']}; quantise an fp32 export")
    src = Path(onnx_dir)
    out = Path(out_dir) if out_dir is not None else default_int8_dir(src)
    tmp = _tmp_dir(out)
    try:
        with _root_log_level(logging.ERROR):
            graphs = {g: dict(spec) for g, spec in meta["graphs"].items()}
            for graph in GRAPHS:
                name = graphs[graph]["file"]
                quantize_dynamic(str(src / name), str(tmp / name), weight_type=QuantType.QInt8)
                graphs[graph]["sha256"] = file_sha256(tmp / name)
        meta = dict(
            meta,
            graphs=graphs,
            precision="int8",
            source_fp32=str(src.resolve()),
            quantization="onnxruntime.quantization.quantize_dynamic(weight_type=QInt8), per tensor",
        )
        meta.pop("max_abs_diff", None)
        atomic_write_text(tmp / SIDECAR, json.dumps(meta, indent=1) + "\n")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _replace_dir(tmp, out)
    return out
