"""The per-step policy as three frozen TorchScript graphs (trace + ``torch.jit.freeze``), behind ``Navigator``'s
interface.

The graphs are traced from the same wrappers as the ONNX export (``export.onnx``: text, panorama, navigate) and
frozen: parameters become constants and eval-mode no-ops (dropout, identity norms) disappear from the graph, so a
step is one graph call instead of some hundreds of module calls. ``optimize_numerics=False``: freezing keeps the
operations as they are (no fused or re-associated products), so a frozen step computes what eager computes.
Traced graphs have no data-dependent control flow (masks are additive biases); they are checked against eager on
inputs of shapes the trace did not see before they are used (DataError beyond ``CHECK_TOLERANCE``).
"""

from __future__ import annotations

import copy
import warnings
from typing import Any

import torch

from ..errors import ConfigError, DataError
from ..models.navigator import Navigator, NavInputs, NavOutputs
from .onnx import (
    CHECK_TOLERANCE,
    NAV_INPUTS,
    NAV_OUTPUTS,
    PANORAMA_INPUTS,
    TEXT_INPUTS,
    _all_inputs,
    _example_inputs,
    _Navigate,
    _Panorama,
    _Text,
)


def _freeze(module: torch.nn.Module, args: tuple) -> torch.jit.ScriptModule:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TracerWarnings on shape checks
        traced = torch.jit.trace(module.eval(), args, check_trace=False)
        return torch.jit.freeze(traced, optimize_numerics=False)


class TorchScriptNavigator:
    """``encode_text``, ``encode_panorama`` and ``navigate`` of a navigator as frozen TorchScript graphs (CPU).

    ``config`` is the navigator's, ``parameters()`` yields one empty CPU tensor (the device the agent places its
    inputs on), ``eval()`` / ``train(False)`` are no-ops; ``max_abs_diff`` is the largest difference from eager
    found by the check at construction.
    """

    training = False

    def __init__(self, model: Navigator):
        on_cpu = all(p.device.type == "cpu" for p in model.parameters())
        cpu = model if on_cpu else copy.deepcopy(model).to("cpu")
        was_training = cpu.training
        cpu.eval()
        try:
            self.config = cpu.config
            x = _example_inputs(cpu.config, batch=2, txt_len=44, n_cand=3, n_visited=6, seed=0)
            feeds = _all_inputs(cpu, x)
            with torch.no_grad():
                probe = cpu.navigate(NavInputs(**{name: feeds[name] for name in NAV_INPUTS}))
                self.nav_outputs = tuple(name for name in NAV_OUTPUTS if getattr(probe, name) is not None)
                self.text = _freeze(_Text(cpu), tuple(feeds[n] for n in TEXT_INPUTS))
                self.panorama = _freeze(_Panorama(cpu), tuple(feeds[n] for n in PANORAMA_INPUTS))
                self.step = _freeze(_Navigate(cpu, self.nav_outputs), tuple(feeds[n] for n in NAV_INPUTS))
                self.max_abs_diff = self._check(cpu)
        finally:
            cpu.train(was_training)

    def _check(self, model: Navigator) -> float:
        """Largest |frozen - eager| over every output, on inputs of shapes the trace did not see."""
        x = _example_inputs(model.config, batch=3, txt_len=19, n_cand=5, n_visited=2, seed=1)
        x.view_mask[1, 30:] = False
        x.gmap_dists[2, 1, 2] = float("inf")
        feeds = _all_inputs(model, x)
        nav = NavInputs(**{name: feeds[name] for name in NAV_INPUTS})
        pairs = [
            ("txt_embeds", feeds["txt_embeds"], self.encode_text(x.txt_ids, x.txt_mask)),
            (
                "view_embeds",
                feeds["view_embeds"],
                self.encode_panorama(x.view_feats, x.view_loc, x.nav_types, x.view_mask),
            ),
        ]
        ref, got = model.navigate(nav), self.navigate(nav)
        pairs += [(name, getattr(ref, name), getattr(got, name)) for name in self.nav_outputs]
        worst = 0.0
        for name, r, g in pairs:
            if r.shape != g.shape:
                raise DataError("torchscript", f"traced {name} has shape {list(g.shape)}, eager {list(r.shape)}")
            worst = max(worst, float((r.float() - g.float()).abs().max()) if r.numel() else 0.0)
        if worst > CHECK_TOLERANCE:
            raise DataError("torchscript", f"traced graphs differ from eager by {worst:.2e} (> {CHECK_TOLERANCE})")
        return worst

    def parameters(self):
        yield torch.empty(0)

    def eval(self) -> "TorchScriptNavigator":
        return self

    def train(self, mode: bool = True) -> "TorchScriptNavigator":
        if mode:
            raise ConfigError("a TorchScript navigator cannot be trained")
        return self

    def encode_text(self, txt_ids, txt_mask):
        """``[B,L] long, [B,L] bool -> [B,L,d]``."""
        return self.text(txt_ids, txt_mask)

    def encode_panorama(self, view_feats, view_loc, nav_types, view_mask):
        """``[B,V,D], [B,V,7], [B,V] long, [B,V] bool -> [B,V,d]``."""
        return self.panorama(view_feats, view_loc, nav_types, view_mask)

    def navigate(self, x: NavInputs, return_attentions: bool = False) -> NavOutputs:
        if return_attentions:
            raise ConfigError("attention maps are not part of a TorchScript navigator")
        outputs = dict(zip(self.nav_outputs, self.step(*(getattr(x, n) for n in NAV_INPUTS))))
        values: dict[str, Any] = {name: outputs.get(name) for name in NAV_OUTPUTS}
        return NavOutputs(**values, attentions=None)
