"""Annotation readers on small hand-written files in the release formats (RxR guide JSONL, SOON JSONL)."""

import json

import pytest

from qad.cli import main
from qad.data.annotations import annotation_file, available_splits, load_episodes
from qad.data.graph import GraphStore
from qad.errors import DataError


def _jsonl(path, records):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(r if isinstance(r, str) else json.dumps(r) for r in records) + "\n")


RXR = {"instruction_id": 17, "path_id": 5, "scan": "scanA", "path": ["a0", "a1", "a4", "a3"], "heading": 0.5,
       "instruction": "walk forward, turn right at the corner and stop by the window", "language": "en-US"}
CORNERS = {c: {"heading": h, "elevation": e} for c, (h, e) in
           zip(("left_top", "right_top", "right_bottom", "left_bottom"),
               ((0.2, 0.6), (0.3, 0.6), (0.3, 0.4), (0.2, 0.4)))}
SOON = {"path_id": 3, "scan": "scanB", "path": ["b0", "b1"], "heading": 1.0,
        "instructions": [{"full": "find the kitchen cabinet in the kitchen next to the fridge", "short": "cabinet"}],
        "bboxes": [{"image_id": "b1", "pseudo_label": {"obj_id": "3"}, "target": CORNERS},
                   {"image_id": "b2", "target": CORNERS}]}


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
    assert soon[0].extras["goal_boxes"]["b1"] == ((0.2, 0.6), (0.3, 0.6), (0.3, 0.4), (0.2, 0.4))


def test_soon_boxes_without_target_corners_are_refused(tiny_root):
    """The release scores SOON grounding by the target's corners (its evaluator fails without them): refused."""
    bare = dict(SOON, bboxes=[{"image_id": "b1", "pseudo_label": {"obj_id": "3"}}])
    _jsonl(tiny_root / "SOON" / "val_unseen.jsonl", [bare])
    with pytest.raises(DataError, match=r"\[path_id 3, bboxes\[0\]\]: bbox has no target corners"):
        load_episodes(tiny_root, "soon", "val_unseen")


def test_a_soon_pseudo_label_that_is_not_an_object_is_refused(tiny_root):
    """A list (or string) pseudo_label would leave the target object unknown without a word: refused, named."""
    for label in (["3"], "3"):
        odd = dict(SOON, bboxes=[{"image_id": "b1", "pseudo_label": label, "target": CORNERS}])
        _jsonl(tiny_root / "SOON" / "val_unseen.jsonl", [odd])
        with pytest.raises(DataError, match=r"\[path_id 3, bboxes\[0\]\]: pseudo_label must be an object with obj_id"):
            load_episodes(tiny_root, "soon", "val_unseen")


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


# ---------------------------------------------------------------- typed fields, duplicates, release layouts
def _r2r_records(tiny_root):
    return json.loads((tiny_root / "R2R" / "R2R_val_unseen.json").read_text())


@pytest.mark.parametrize("field, value, message", [
    ("instructions", "walk to the door", "field instructions must be a list, got str"),
    ("heading", "east", "field heading must be a finite number"),
    ("heading", float("nan"), "field heading must be a finite number"),
    ("path", "b0", "field path must be a non-empty list of viewpoint ids"),
    ("path", ["b0", 7], "field path must be a non-empty list of viewpoint ids"),
    ("path_id", [5], "field path_id must be a string or an integer"),
    ("instructions", ["fine", {"text": "no"}], "instruction 1 must be a string, got dict"),
])
def test_wrong_field_types_are_refused_in_one_line(tiny_root, capsys, field, value, message):
    records = _r2r_records(tiny_root)
    records[1][field] = value
    path = tiny_root / "R2R" / "R2R_val_unseen.json"
    path.write_text(json.dumps(records))
    with pytest.raises(DataError, match=message) as err:
        load_episodes(tiny_root, "r2r", "val_unseen")
    assert str(path) in str(err.value) and f"[path_id {records[1]['path_id']}]" in str(err.value)
    # through the command line: one line, exit 2
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(tiny_root / "o.json")]) == 2
    err_lines = capsys.readouterr().err.strip().splitlines()
    assert len(err_lines) == 1 and message.split(" must")[0] in err_lines[0]
    assert not (tiny_root / "o.json").exists()


def test_a_duplicated_record_is_refused(tiny_root):
    records = _r2r_records(tiny_root)
    (tiny_root / "R2R" / "R2R_val_unseen.json").write_text(json.dumps(records + [records[0]]))
    with pytest.raises(DataError, match=r"\[5_0\]: two records give this instr_id"):
        load_episodes(tiny_root, "r2r", "val_unseen")


def test_enc_files_are_read_under_their_release_names(tiny_root):
    """DUET's R2R_<split>_enc.json (also under R2R/annotations/): the same episodes, instr_encodings not used."""
    records = _r2r_records(tiny_root)
    plain = load_episodes(tiny_root, "r2r", "val_unseen")
    (tiny_root / "R2R" / "R2R_val_unseen.json").unlink()
    enc = [dict(r, instr_encodings=[[101, 7, 102]] * 3) for r in records]
    target = tiny_root / "R2R" / "annotations" / "R2R_val_unseen_enc.json"
    target.parent.mkdir()
    target.write_text(json.dumps(enc))
    assert annotation_file(tiny_root, "r2r", "val_unseen") == target
    assert [(e.instr_id, e.path, e.instruction) for e in load_episodes(tiny_root, "r2r", "val_unseen")] == \
        [(e.instr_id, e.path, e.instruction) for e in plain]
    assert "val_unseen" in available_splits(tiny_root, "r2r")


def test_reverie_without_boxes_is_refused(tiny_root, capsys):
    """Without REVERIE/BBox the goal sets and object ids cannot be had: no silent 'path end' fallback."""
    import shutil

    shutil.rmtree(tiny_root / "REVERIE" / "BBox")
    with pytest.raises(DataError, match="REVERIE needs the object boxes"):
        load_episodes(tiny_root, "reverie", "val_unseen")
    code = main(["baseline", "--agent", "shortest", "--data-root", str(tiny_root), "--dataset", "reverie",
                 "--out", str(tiny_root / "o.json")])
    assert code == 2 and "REVERIE needs the object boxes" in capsys.readouterr().err
    assert not (tiny_root / "o.json").exists()


def test_reverie_goal_set_is_what_sees_the_object(tiny_root):
    """The release's success rule: the goal set is the viewpoints boxing the object, the path's end not added."""
    reverie = json.loads((tiny_root / "REVERIE" / "REVERIE_val_unseen.json").read_text())
    reverie[0]["path"] = ["a0", "a1"]          # a1 does not box object 7 (a2 and a3 do)
    (tiny_root / "REVERIE" / "REVERIE_val_unseen.json").write_text(json.dumps(reverie))
    episode = load_episodes(tiny_root, "reverie", "val_unseen")[0]
    assert episode.instr_id == "9_7_0" and episode.goals == ["a2", "a3"]
