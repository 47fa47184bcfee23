"""Annotation readers on small hand-written files in the release formats (RxR guide JSONL, SOON JSONL)."""

import json

import pytest

from qad.data.annotations import load_episodes
from qad.data.graph import GraphStore
from qad.errors import DataError


def _jsonl(path, records):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(r if isinstance(r, str) else json.dumps(r) for r in records) + "\n")


RXR = {"instruction_id": 17, "path_id": 5, "scan": "scanA", "path": ["a0", "a1", "a4", "a3"], "heading": 0.5,
       "instruction": "walk forward, turn right at the corner and stop by the window", "language": "en-US"}
SOON = {"path_id": 3, "scan": "scanB", "path": ["b0", "b1"], "heading": 1.0,
        "instructions": [{"full": "find the kitchen cabinet in the kitchen next to the fridge", "short": "cabinet"}],
        "bboxes": [{"image_id": "b1", "pseudo_label": {"obj_id": "3"}}, {"image_id": "b2"}]}


def test_rxr_and_soon_readers(tiny_root):
    graphs = GraphStore(tiny_root)
    _jsonl(tiny_root / "RxR" / "rxr_val_unseen_guide.jsonl", [RXR, dict(RXR, instruction_id=18, language="hi-IN")])
    _jsonl(tiny_root / "SOON" / "val_unseen.jsonl", [SOON])
    rxr = load_episodes(tiny_root, "rxr", "val_unseen", graphs)
    assert [e.instr_id for e in rxr] == ["17"]                       # English only
    assert rxr[0].path == RXR["path"] and rxr[0].goals == ["a3"]
    soon = load_episodes(tiny_root, "soon", "val_unseen", graphs)
    assert soon[0].instr_id == "3_0" and soon[0].goals == ["b1", "b2"] and soon[0].obj_id == "3"
    assert "kitchen cabinet" in soon[0].instruction


@pytest.mark.parametrize("dataset,folder,name,bad,record", [
    ("rxr", "RxR", "rxr_val_unseen_guide.jsonl", {k: v for k, v in RXR.items() if k != "path"}, "instruction_id 17"),
    ("rxr", "RxR", "rxr_val_unseen_guide.jsonl", dict(RXR, path=["a0", "zz"]), "17"),
    ("rxr", "RxR", "rxr_val_unseen_guide.jsonl", "{not json", "line 2"),
    ("soon", "SOON", "val_unseen.jsonl", dict(SOON, bboxes=[{"heading": 1}]), "path_id 3"),
    ("soon", "SOON", "val_unseen.jsonl", dict(SOON, instructions=[{"short": "x"}]), "path_id 3"),
    ("soon", "SOON", "val_unseen.jsonl", dict(SOON, scan="nowhere"), "3_0"),
])
def test_malformed_records_are_named(tiny_root, dataset, folder, name, bad, record):
    good = RXR if dataset == "rxr" else SOON
    path = tiny_root / folder / name
    _jsonl(path, [good, bad])
    with pytest.raises(DataError) as err:
        load_episodes(tiny_root, dataset, "val_unseen")
    assert str(path) in str(err.value) and record in str(err.value)
    kept = load_episodes(tiny_root, dataset, "val_unseen", strict=False) if not isinstance(bad, str) else None
    if kept is not None:
        assert len(kept) == 1                                          # the bad record is skipped, counted
