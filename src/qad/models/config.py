"""The navigator's configuration (one dataclass, JSON round trip) and the preset registry.

Presets
-------
``teacher`` / ``student``: the paper's QAD pair at width 768 (12 heads, K_L = K_G = 32); depths
(text / panorama / NQG / IQA) 6/2/4/3 and 1/1/1/1. ``dense``: DUET-style cross-modal layers at teacher
size (text 6, panorama 2, 4 cross-modal layers per branch). ``shared``: one branch-agnostic query bank of
K_L + K_G slots, teacher depths.

``student-narrow``: the paper's student depths at width 384 (6 heads): 9.9% of the teacher's parameters
without the word table, which ``student`` at width 768 cannot reach (one 768-wide layer per module is
already ~44 M); NTD then projects its queries to the teacher's width.

``student-small`` is the CPU student: depths 1/1/1/1 at width 128 (4 heads), about 11% of
``teacher-small``'s parameters without the word table (the one MiniLM text layer alone is 1.8 M).

``demo-teacher`` / ``demo-student``: ``qad demo``'s pair, small enough to ship (``qad/demo_weights``, under 25 MB):
the teacher a frozen MiniLM-L6 (``text_frozen``: its weights are the package's, so checkpoints can leave them out)
under a 152-wide navigator at the paper's depths 6/2/4/3 and K_L = K_G = 32; the student reads the frozen word
embeddings with no text layer (``text_layers`` 0) under a 64-wide navigator at depths 1/1/1, the same slots.

``*-small``: CPU-sized versions for training on R2R here. Width 384 equals MiniLM's, so the
pretrained text encoder feeds the navigator without a projection; 6 heads keep 64-dim heads as at 768;
K_L = K_G = 16 is below the typical token count of each branch (1 + ~37 panorama tokens locally,
~10-30 map nodes globally), so the slots still compress; depths 6/2/2/2 (teacher) vs 1/1/1/1 (student).
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

from ..data.geometry import HEADING_RULES
from ..errors import ConfigError
from ..schema import above, at_least, between, check_dict, check_fields, one_of

INTERACTIONS = ("qad", "dense", "shared")
STATE_POOLINGS = ("mean", "slots")

# Ranges and choices of NavigatorConfig's fields (the types come from its annotations): qad.schema.
CONFIG_RULES = {
    "interaction": one_of(*INTERACTIONS),
    "heading_rule": one_of(*HEADING_RULES),
    "state_pooling": one_of(*STATE_POOLINGS),
    **{
        name: at_least(1)
        for name in (
            "hidden_size",
            "num_heads",
            "ffn_mult",
            "img_feat_dim",
            "max_steps",
            "num_local_queries",
            "num_global_queries",
        )
    },
    **{
        name: at_least(0)
        for name in ("text_layers", "pano_layers", "nqg_layers", "iqa_layers", "cross_layers", "obj_feat_dim")
    },
    "dropout": between(0, 1, hi_open=True),
    "slot_init_std": above(0),
    "feat_dropout": between(0, 1, hi_open=True),
}


@dataclass
class NavigatorConfig:
    """Everything that fixes a navigator's architecture (and its two dropout rates)."""

    interaction: str = "qad"  # qad (NQG + IQA), dense (DUET-style), shared (one query bank)
    hidden_size: int = 768
    num_heads: int = 12
    ffn_mult: int = 4  # FFN inner width = ffn_mult * hidden_size
    text_encoder: str | None = None  # None: packaged MiniLM-L6; else a local Hugging Face BERT folder
    text_init: bool = True  # load the text encoder's pretrained weights (False: random init)
    text_layers: int = 6  # 0: the pretrained embeddings only (word + position + LayerNorm), no transformer layer
    text_frozen: bool = False  # the text backbone is not trained (True with text_init: the packaged weights)
    pano_layers: int = 2
    nqg_layers: int = 4  # qad/shared: query-generator blocks (per branch for qad)
    iqa_layers: int = 3  # qad/shared: aligner layers
    cross_layers: int = 4  # dense: cross-modal layers per branch
    num_local_queries: int = 32  # K_L
    num_global_queries: int = 32  # K_G
    # std of the learnable slots' N(0, std) init: at 0.02 (BERT's) a slot's norm is ~0.02 sqrt(d), some 30x
    # below the first NQG block's update, so the residual stream loses which slot it was and the K slots leave
    # the NQG as one direction (docs/results.md, "Query slots"); 1.0 keeps them apart (DETR's N(0, 1) queries), yet
    # cost demo-student 13 SR trained alone on the small world, so no preset uses it yet
    slot_init_std: float = 0.02
    use_nqg: bool = True  # False: the aligner runs on the branch tokens themselves
    use_iqa: bool = True  # False: no aligner; the policy head reads [queries; instruction]
    state_scoring: bool = True  # qad/shared: policy head adds bilinear token-vs-pooled-F* scores
    state_pooling: str = "mean"  # state scores against the mean of F* ("mean") or each slot ("slots")
    # Additions to the paper, each on by default and off by name (``PAPER_SWITCHES`` turns them all off):
    slot_dist_bias: bool = True  # NQG: per-slot graph-distance bias a_k * dist(current, j) on global keys
    nqg_attn_residual: bool = True  # NQG: Q + CoAttn(Q, v, v); False: eq. 1 as written, Q~ = CoAttn(Q, v, v)
    iqa_self_residual: bool = True  # IQA: Q + MHSA(Q); False: eq. 3 as written, Q^ = MHSA(Q)
    query_norm: bool = True  # a final LayerNorm on the NQG's queries (the distilled ones); False: as emitted
    state_norm: bool = True  # a final LayerNorm on the IQA's F*; False: F* as eq. 5 writes it
    obj_text_match: bool = True  # goal tasks: object tokens also scored by a bilinear instruction match
    img_feat_dim: int = 768
    obj_feat_dim: int = 0  # 0: object tokens share the view projection (same width)
    max_steps: int = 100  # size of the step-id embedding table
    dropout: float = 0.1
    feat_dropout: float = 0.4  # on raw view/object features, training only
    # where the environment turns the agent (qad.data.geometry.HEADING_RULES), which every relative angle the weights
    # learnt depends on: "simulator" (DUET's substrate) in the paper's presets; "exact" for the demo's pair and any
    # config saved before the field existed
    heading_rule: str = "exact"

    def __post_init__(self):
        self.validate()

    def validate(self, source: str | None = None) -> None:
        """Types and ranges of every field (``CONFIG_RULES``, qad.schema), then the rules between fields."""
        check_fields(self, CONFIG_RULES, source)
        if self.hidden_size % self.num_heads:
            raise ConfigError(f"hidden_size {self.hidden_size} is not divisible by num_heads {self.num_heads}")
        if self.interaction == "dense" and self.cross_layers < 1:
            raise ConfigError("interaction 'dense' needs cross_layers >= 1")
        if self.interaction != "dense" and self.use_nqg and self.nqg_layers < 1:
            raise ConfigError("use_nqg needs nqg_layers >= 1 (or set use_nqg false)")
        if self.interaction != "dense" and self.use_iqa and self.iqa_layers < 1:
            raise ConfigError("use_iqa needs iqa_layers >= 1 (or set use_iqa false)")

    @property
    def feat_dim(self) -> int:
        """Width of ``view_feats``: views use the first img_feat_dim columns, objects the first obj_feat_dim."""
        return max(self.img_feat_dim, self.obj_feat_dim)

    def replace(self, source: str | None = None, **changes) -> "NavigatorConfig":
        """A copy with ``changes``: unknown names and bad values are a ConfigError (naming ``source``)."""
        check_dict(type(self), changes, CONFIG_RULES, source)
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict, source: str = "config") -> "NavigatorConfig":
        """A config from a dict of its fields (the rest default); every value checked, errors name ``source``."""
        check_dict(cls, data, CONFIG_RULES, source)
        try:
            return cls(**data)
        except ConfigError as exc:  # a rule between fields
            raise ConfigError(f"{source}: {exc}") from None

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n"

    @classmethod
    def from_json_file(cls, path: str | os.PathLike) -> "NavigatorConfig":
        from ..paths import read_json

        path = Path(path)
        return cls.from_dict(read_json(path, missing="config file not found"), source=str(path))


# The paper's formulas as written and none of the additions (docs/design.md "Paper mode").
PAPER_SWITCHES = dict(
    state_scoring=False,
    slot_dist_bias=False,
    nqg_attn_residual=False,
    iqa_self_residual=False,
    query_norm=False,
    state_norm=False,
    obj_text_match=False,
)

_TEACHER = dict(
    heading_rule="simulator",
    hidden_size=768,
    num_heads=12,
    text_layers=6,
    pano_layers=2,
    nqg_layers=4,
    iqa_layers=3,
    num_local_queries=32,
    num_global_queries=32,
)
_STUDENT = dict(_TEACHER, text_layers=1, pano_layers=1, nqg_layers=1, iqa_layers=1)
_DENSE = dict(interaction="dense", heading_rule="simulator", text_layers=6, pano_layers=2)
_SMALL = dict(hidden_size=384, num_heads=6, num_local_queries=16, num_global_queries=16)

PRESETS: dict[str, dict] = {
    "teacher": dict(_TEACHER),
    "student": dict(_STUDENT),
    "dense": dict(_DENSE, hidden_size=768, num_heads=12, cross_layers=4),
    "shared": dict(_TEACHER, interaction="shared"),
    "teacher-small": dict(_TEACHER, **_SMALL, nqg_layers=2, iqa_layers=2),
    "student-small": {**_STUDENT, **_SMALL, "hidden_size": 128, "num_heads": 4},
    "student-narrow": dict(_STUDENT, hidden_size=384, num_heads=6),
    "dense-small": dict(_DENSE, hidden_size=384, num_heads=6, cross_layers=2),
    "shared-small": dict(_TEACHER, **_SMALL, interaction="shared", nqg_layers=2, iqa_layers=2),
    # paper mode: the formulas as written (PAPER_SWITCHES); teacher-paper at the paper's stated sizes,
    # student-paper the paper's depths at the width nearest its 9.56 M / 1.92 GFLOPs (docs/results-efficiency.md)
    "teacher-paper": dict(_TEACHER, **PAPER_SWITCHES),
    "student-paper": dict(_STUDENT, **PAPER_SWITCHES, hidden_size=256, num_heads=4),
    "teacher-paper-small": dict(_TEACHER, **_SMALL, nqg_layers=2, iqa_layers=2, **PAPER_SWITCHES),
    # ``qad demo``'s pair (shipped weights, qad/demo_weights): a frozen MiniLM teacher with a narrow navigator,
    # and a student that reads the frozen word embeddings without any text layer
    "demo-teacher": dict(_TEACHER, hidden_size=152, num_heads=4, text_frozen=True, heading_rule="exact"),
    "demo-student": dict(_STUDENT, hidden_size=64, num_heads=2, text_layers=0, text_frozen=True, heading_rule="exact"),
    "student-paper-small": {**_STUDENT, **_SMALL, "hidden_size": 128, "num_heads": 4, **PAPER_SWITCHES},
}


def list_presets() -> list[str]:
    return list(PRESETS)


def get_config(name: str, paper: bool = False, **overrides) -> NavigatorConfig:
    """A fresh config of preset ``name`` with ``overrides`` applied (unknown keys are an error);
    ``paper=True`` also applies ``PAPER_SWITCHES`` (before ``overrides``)."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}: choose from {', '.join(PRESETS)}")
    switches = PAPER_SWITCHES if paper else {}
    return NavigatorConfig().replace(source=f"preset {name}", **{**PRESETS[name], **switches, **overrides})
