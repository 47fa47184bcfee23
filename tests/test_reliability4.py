"""Issue 34, fourth pass: what the third left, and a fresh hostile round. Each test asserts what survives on disk
and the one line printed (docs/reliability.md lists each promise with its test)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from qad.cli import main
from qad.models import get_config
from test_reliability3 import TINY, _one_line, _snapshot, _train_args, trained  # noqa: F401  (a fixture)


def _records(path: Path) -> list:
    return json.loads(path.read_text())


def _lose_goal(path: Path, n: int) -> str:
    """Record ``n`` of an R2R file keeps only its start (no distance): a record without a goal. Its first id."""
    records = _records(path)
    records[n]["path"] = records[n]["path"][:1]
    records[n].pop("distance", None)
    path.write_text(json.dumps(records))
    return f"{records[n]['path_id']}_0"


# ------------------------------------------------------------------ 1. one bad validation record
def test_one_bad_record_of_a_validation_split_is_named_with_its_file(tiny_root, tmp_path, capsys):
    """One record of val_unseen without a goal: train, evaluate and baseline name that file and record (never "a
    test split"), and train makes no run folder. Before, training scored 6 of its 9 episodes without a word."""
    ann = tiny_root / "R2R" / "R2R_val_unseen.json"
    bad = _lose_goal(ann, 1)
    out = tmp_path / "run"
    assert main(_train_args(tiny_root, tmp_path, out)) == 2
    line = _one_line(capsys, str(ann), f"[{bad}]", "3 of its 9 episodes have no goal")
    assert "test split" not in line and not out.exists()
    preds = tmp_path / "p.json"
    kept = json.dumps([{"instr_id": "5_0", "trajectory": [["b0", 0.0, 0.0]]}])
    for argv in (["evaluate", "--preds", str(preds)], ["baseline", "--agent", "stop", "--out", str(preds)]):
        preds.write_text(kept)
        assert main([*argv, "--data-root", str(tiny_root)]) == 2
        _one_line(capsys, str(ann), f"[{bad}]")
        assert preds.read_text() == kept


def test_a_validation_split_whose_only_record_lost_its_goal_names_the_split(tiny_root, tmp_path, capsys):
    """val_seen's one record without a goal: the whole split has none. Train would have dropped val_seen from every
    validation without a word; evaluate called it "a test split". Both now name the split and its file."""
    ann = tiny_root / "R2R" / "R2R_val_seen.json"
    bad = _lose_goal(ann, 0)
    out = tmp_path / "run"
    assert main(_train_args(tiny_root, tmp_path, out)) == 2
    line = _one_line(capsys, str(ann), "split val_seen", "cannot validate the run")
    assert "test split" not in line and not out.exists()
    preds = tmp_path / "p.json"
    preds.write_text(json.dumps([{"instr_id": bad, "trajectory": [["a2", 0.0, 0.0]]}]))
    assert main(["evaluate", "--data-root", str(tiny_root), "--split", "val_seen", "--preds", str(preds)]) == 2
    line = _one_line(capsys, str(ann), "split val_seen", "cannot be scored")
    assert "test split" not in line
    assert main(["baseline", "--agent", "shortest", "--data-root", str(tiny_root), "--split", "val_seen",
                 "--out", str(tmp_path / "s.json")]) == 2
    _one_line(capsys, str(ann), "split val_seen", "cannot run the shortest agent")
    # the test split is still called one, with its file
    preds.write_text(json.dumps([{"instr_id": "8_0", "trajectory": [["b2", 0.0, 0.0]]}]))
    assert main(["evaluate", "--data-root", str(tiny_root), "--split", "test", "--preds", str(preds)]) == 2
    _one_line(capsys, str(tiny_root / "R2R" / "R2R_test.json"), "split test", "a test split's goals are unreleased")


def test_a_damaged_record_is_skipped_and_counted_when_not_strict(tiny_root, capsys):
    from qad.data.annotations import load_episodes

    _lose_goal(tiny_root / "R2R" / "R2R_val_unseen.json", 2)
    said = []
    episodes = load_episodes(tiny_root, "r2r", "val_unseen", strict=False, report=said.append)
    assert len(episodes) == 6 and all(ep.has_goal for ep in episodes)
    assert said == [f"{tiny_root / 'R2R' / 'R2R_val_unseen.json'}: skipped 3 invalid episode(s)"]


# ------------------------------------------------------------------ 2. output equal to input: viz, features
@pytest.mark.parametrize("case", ["curves", "tradeoff", "trajectory", "episode record", "episode weights"])
def test_viz_never_writes_over_its_inputs(trained, tmp_path, capsys, case):  # noqa: F811
    root, run = trained
    copy = tmp_path / "run"
    shutil.copytree(run, copy, symlinks=True)
    preds = tmp_path / "preds.json"
    assert main(["baseline", "--agent", "stop", "--data-root", str(root), "--out", str(preds)]) == 0
    results = tmp_path / "chart.json"
    results.write_text(json.dumps({"models": {"m": {"gflops": 1.0, "params": 2}}, "results": {"m": {"sr": 50.0}}}))
    capsys.readouterr()
    weights = (copy / "best").resolve() / "config.json"
    argv, victim = {
        "curves": (["curves", "--log", str(copy / "log.jsonl")], copy / "log.jsonl"),
        "tradeoff": (["tradeoff", "--results", str(results)], results),
        "trajectory": (["trajectory", "--data-root", str(root), "--preds", str(preds), "--instr-id", "5_0"], preds),
        "episode record": (["episode", "--data-root", str(root), "--run", str(copy), "--instr-id", "5_0"],
                           copy / "run.json"),
        "episode weights": (["episode", "--data-root", str(root), "--run", str(copy), "--instr-id", "5_0"], weights),
    }[case]
    before = _snapshot(tmp_path)
    assert main(["viz", *argv, "--out", str(victim)]) == 2
    _one_line(capsys, str(victim), "an input of this command")
    assert _snapshot(tmp_path) == before


def test_viz_still_writes_beside_its_inputs(trained, tmp_path, capsys):  # noqa: F811
    root, run = trained
    out = tmp_path / "curves.png"
    assert main(["viz", "curves", "--log", str(run / "log.jsonl"), "--out", str(out)]) == 0
    assert out.read_bytes().startswith(b"\x89PNG")


def test_features_build_never_writes_into_what_it_reads_nor_over_your_features(tiny_root, tmp_path, capsys):
    from qad.data.text import resolve_encoder_dir

    enc = tmp_path / "enc"
    shutil.copytree(resolve_encoder_dir(None), enc)
    mine = tiny_root / "features"
    mine.mkdir()
    (mine / "views.h5").write_bytes(b"my own features")
    cases = [
        (tiny_root, "is the data root it reads"),
        (tiny_root / "connectivity", "an input of this command"),
        (tiny_root / "REVERIE" / "BBox", "an input of this command"),
        (enc, "an input of this command"),
        (mine, "was not written by qad features build"),
    ]
    before = _snapshot(tiny_root), _snapshot(enc)
    for out, needle in cases:
        assert main(["features", "build", "--data-root", str(tiny_root), "--encoder", str(enc),
                     "--out", str(out)]) == 2
        _one_line(capsys, needle)
    assert (_snapshot(tiny_root), _snapshot(enc)) == before
    built = tmp_path / "built"                      # a new folder, then its own output again: accepted
    for _ in range(2):
        assert main(["features", "build", "--data-root", str(tiny_root), "--out", str(built)]) == 0
    assert (built / "views.h5").is_file() and (built / "objects.h5").is_file()


@pytest.mark.parametrize("case", ["model weights", "skybox", "objects is out", "connectivity"])
def test_features_extract_never_writes_over_its_inputs(tiny_root, tmp_path, capsys, case):
    model, sky = tmp_path / "vit", tmp_path / "sky"
    model.mkdir()
    (model / "model.safetensors").write_bytes(b"weights")
    (model / "config.json").write_text("{}")
    (sky / "scanA").mkdir(parents=True)
    (sky / "scanA" / "a0_skybox_small.jpg").write_bytes(b"jpeg")
    conn = tiny_root / "connectivity" / "scanA_connectivity.json"
    out, objects = {
        "model weights": (model / "model.safetensors", None),
        "skybox": (sky / "scanA" / "a0_skybox_small.jpg", None),
        "objects is out": (tmp_path / "v.h5", tmp_path / "v.h5"),
        "connectivity": (conn, None),
    }[case]
    before = _snapshot(tmp_path)
    argv = ["features", "extract", "--data-root", str(tiny_root), "--skyboxes", str(sky), "--model", str(model),
            "--out", str(out), "--force", "--no-progress"]
    assert main(argv + ([] if objects is None else ["--objects", str(objects)])) == 2
    _one_line(capsys, "an input of this command")
    assert _snapshot(tmp_path) == before


# ------------------------------------------------------------------ 3. validation splits in the library
@pytest.mark.parametrize("name", ["/tmp/elsewhere", "../outside", "preds/../../x", "a/b", ""])
def test_the_library_refuses_validation_splits_that_are_paths(tiny_root, tmp_path, name):
    """TrainConfig itself (not only the command line): a validation split is a name, so its predictions
    (preds/<name>_iter<N>.json) stay inside the run folder."""
    import dataclasses

    from qad.errors import ConfigError
    from qad.train.config import TrainConfig, make_train_config

    with pytest.raises(ConfigError, match="not a path"):
        TrainConfig(val_splits=(name,))
    with pytest.raises(ConfigError, match="not a path"):
        dataclasses.replace(TrainConfig(), val_splits=("val_unseen", name))
    with pytest.raises(ConfigError, match="recipe.json: val_splits"):
        TrainConfig.from_dict({"val_splits": [name]}, "recipe.json")
    with pytest.raises(ConfigError, match="not a path"):
        make_train_config({"val_splits": [name]})
    assert TrainConfig(val_splits=("val_seen", "val_unseen.v2")).val_splits == ("val_seen", "val_unseen.v2")


def test_a_library_run_writes_validation_predictions_inside_its_folder(tiny_root, tmp_path):
    from qad.train.config import TrainConfig
    from qad.train.runs import plan_run, run

    spec = tmp_path / "tiny.json"
    spec.write_text(get_config("student", **TINY).to_json())
    cfg = TrainConfig(iters=2, batch_size=3, val_every=2, train_alg="imitation", val_splits=("val_unseen",))
    out = tmp_path / "run"
    run(plan_run(out, cfg, str(spec), data_root=str(tiny_root)), progress=False)
    assert sorted(p.name for p in (out / "preds").iterdir()) == ["val_unseen_iter2.json"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["qad_cache", "run", "tiny.json", "tiny_root"]


# ------------------------------------------------------------------ 4. a --text-encoder transformers refuses
@pytest.mark.parametrize("case", ["pickled weights only", "broken config.json", "unknown model type",
                                  "damaged safetensors", "no tokenizer"])
def test_a_text_encoder_transformers_refuses_is_one_line_and_leaves_no_out(tiny_root, tmp_path, capsys, case):
    from qad.data.text import resolve_encoder_dir

    enc = tmp_path / "enc"
    shutil.copytree(resolve_encoder_dir(None), enc)
    if case == "pickled weights only":
        (enc / "model.safetensors").unlink()
        (enc / "pytorch_model.bin").write_bytes(b"\x80\x04not really a checkpoint")
        needle = "holds pytorch_model.bin, a pickle qad never loads"
    elif case == "broken config.json":
        (enc / "config.json").write_text('{"hidden_size": ')
        needle = "cannot read its config.json"
    elif case == "unknown model type":
        (enc / "config.json").write_text('{"model_type": "not-a-model"}')
        needle = "cannot read its config.json"
    elif case == "damaged safetensors":
        (enc / "model.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{broken}")
        needle = "not a readable safetensors file"
    else:
        for name in ("vocab.txt", "tokenizer.json", "tokenizer_config.json", "special_tokens_map.json"):
            (enc / name).unlink(missing_ok=True)
        needle = "every word would read as [UNK]"
    for command, extra in (("train", ["--config", "student-small"]),
                           ("distill", ["--teacher", str(tmp_path / "no-teacher"), "--pretrain-iters", "0"])):
        out = tmp_path / "out" / command
        assert main([command, "--data-root", str(tiny_root), *extra, "--iters", "1", "--text-encoder", str(enc),
                     "--no-progress", "--out", str(out)]) == 2
        _one_line(capsys, f"--text-encoder {enc}", needle)
        assert not out.exists() and not out.parent.exists()


def test_a_run_refused_after_its_folder_was_made_leaves_no_empty_folder(tiny_root, tmp_path, capsys):
    """A refusal met once the run folder exists removes the folder the run made (when it holds nothing); a folder
    that was there before, or one a record was written to, stays."""
    from qad.train.rundir import run_directory

    out = tmp_path / "new" / "run"
    with pytest.raises(ValueError), run_directory(out, kind="train"):
        (out / "tb").mkdir()
        raise ValueError("refused after the folder was made")
    assert not out.exists()
    mine = tmp_path / "mine"
    mine.mkdir()
    with pytest.raises(ValueError), run_directory(mine, kind="train"):
        raise ValueError("refused")
    assert mine.is_dir()
    with pytest.raises(ValueError), run_directory(out, kind="train"):
        (out / "log.jsonl").write_text("{}\n")
        raise ValueError("refused after a record was written")
    assert (out / "log.jsonl").read_text() == "{}\n"


# ------------------------------------------------------------------ 5. the fresh hostile round
@pytest.mark.parametrize("field, value, needle", [
    ("instructions", [], "field instructions is an empty list: the record gives no episode"),
    ("heading", 270, "field heading 270 is not an angle in radians (degrees?)"),
    ("distance", -3, "field distance must be a finite number of metres >= 0, got -3"),
])
def test_records_that_give_no_episode_or_a_wrong_start_are_refused(tiny_root, tmp_path, capsys, field, value,
                                                                   needle):
    """Before: a record without instructions dropped out of every count; a heading in degrees (270) started the
    agent facing another way; a negative reference distance was kept."""
    ann = tiny_root / "R2R" / "R2R_val_unseen.json"
    records = _records(ann)
    records[0][field] = value
    ann.write_text(json.dumps(records))
    out = tmp_path / "p.json"
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(out)]) == 2
    _one_line(capsys, str(ann), "[path_id 5]", needle)
    assert not out.exists()


def test_an_empty_validation_split_is_refused(tiny_root, tmp_path, capsys):
    """An empty val_unseen: train validated on val_seen alone and printed its best as "(val_unseen)"."""
    ann = tiny_root / "R2R" / "R2R_val_unseen.json"
    ann.write_text("[]")
    out = tmp_path / "run"
    assert main(_train_args(tiny_root, tmp_path, out)) == 2
    _one_line(capsys, str(ann), "split val_unseen holds no episodes, so it cannot validate the run")
    assert not out.exists()
    preds = tmp_path / "p.json"
    preds.write_text(json.dumps([{"instr_id": "5_0", "trajectory": [["b0", 0.0, 0.0]]}]))
    assert main(["evaluate", "--data-root", str(tiny_root), "--preds", str(preds)]) == 2
    _one_line(capsys, str(ann), "split val_unseen holds no episodes, so it cannot be scored")


def test_the_printed_best_names_the_split_that_chose_it(tiny_root, tmp_path, capsys):
    recipe = tmp_path / "recipe.json"
    recipe.write_text(json.dumps({"val_splits": ["val_seen"]}))
    assert main(_train_args(tiny_root, tmp_path, tmp_path / "run", "--train-config", str(recipe))) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.endswith("(val_seen)") and "val_unseen" not in line, line


def test_a_byte_order_mark_is_read_past(tiny_root, tmp_path, capsys):
    """An annotation or prediction file saved with a UTF-8 byte-order mark (Windows editors) scores as without."""
    preds = tmp_path / "p.json"
    assert main(["baseline", "--agent", "shortest", "--data-root", str(tiny_root), "--out", str(preds)]) == 0
    plain = tmp_path / "plain.json"
    assert main(["evaluate", "--data-root", str(tiny_root), "--preds", str(preds), "--out", str(plain)]) == 0
    for path in (tiny_root / "R2R" / "R2R_val_unseen.json", preds):
        path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    marked = tmp_path / "marked.json"
    assert main(["evaluate", "--data-root", str(tiny_root), "--preds", str(preds), "--out", str(marked)]) == 0
    assert json.loads(marked.read_text())["summary"] == json.loads(plain.read_text())["summary"]
    assert json.loads(plain.read_text())["summary"]["sr"] == 100.0


@pytest.mark.parametrize("case", ["a list", "no weights entry", "a number"])
def test_a_damaged_digest_record_is_refused_not_skipped(trained, tmp_path, capsys, case):  # noqa: F811
    """A trainer_state.json whose sha256 is damaged loaded unchecked, as an older checkpoint without digests."""
    root, run = trained
    copy = tmp_path / "run"
    shutil.copytree(run, copy, symlinks=True)
    record = (copy / "best").resolve() / "trainer_state.json"
    state = json.loads(record.read_text())
    if case == "a list":
        state["sha256"] = list(state["sha256"].values())
    elif case == "no weights entry":
        del state["sha256"]["model.safetensors"]
    else:
        state["sha256"]["model.safetensors"] = 7
    record.unlink()  # best/ and last/ may share the file (a hard link): change this copy only
    record.write_text(json.dumps(state))
    out = tmp_path / "p.json"
    assert main(["predict", "--run", str(copy), "--out", str(out)]) == 2
    _one_line(capsys, str(copy / "best" / "trainer_state.json"), "sha256 records no digest of model.safetensors")
    assert not out.exists()


def test_a_tradeoff_of_fractions_is_refused(tmp_path, capsys):
    results = tmp_path / "r.json"
    results.write_text(json.dumps({"models": {"a": {"gflops": 1.0}, "b": {"gflops": 2.0}},
                                   "results": {"a": {"sr": 0.55}, "b": {"sr": 0.61}}}))
    out = tmp_path / "chart.png"
    assert main(["viz", "tradeoff", "--results", str(results), "--out", str(out)]) == 2
    _one_line(capsys, str(results), "every sr is at most 1 (a 0.55, b 0.61): fractions?")
    assert not out.exists()
    results.write_text(json.dumps({"models": {"a": {"gflops": 1.0}}, "results": {"a": {"sr": 55}, "b": {
        "sr": 0.5, "gflops": 3.0}}}))
    assert main(["viz", "tradeoff", "--results", str(results), "--out", str(out)]) == 0   # one real 0.5 % is fine


def test_an_output_under_a_file_is_named_before_any_work(tiny_root, tmp_path, capsys):
    preds = tmp_path / "p.json"
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(preds)]) == 0
    capsys.readouterr()
    kept = preds.read_bytes()
    assert main(["viz", "trajectory", "--data-root", str(tiny_root), "--preds", str(preds), "--instr-id", "5_0",
                 "--out", str(preds / "x.png")]) == 2
    _one_line(capsys, f"{preds} is a file, not a directory")
    assert main(["features", "build", "--data-root", str(tiny_root), "--out", str(preds)]) == 2
    _one_line(capsys, f"--out {preds}: is a file, not a folder")
    assert preds.read_bytes() == kept and sorted(p.name for p in tmp_path.iterdir()) == ["p.json", "qad_cache",
                                                                                      "tiny_root"]


def test_a_best_checkpoint_without_its_weights_is_named_not_replaced_by_last(trained, tmp_path, capsys):  # noqa: F811
    """best/ damaged (its weights gone, or best/ a link to a deleted folder): predict used last/ without a word."""
    root, run = trained
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    (copy / "best" / "model.safetensors").unlink()
    preds = tmp_path / "p.json"
    assert main(["predict", "--run", str(copy), "--data-root", str(root), "--out", str(preds)]) == 2
    _one_line(capsys, str(copy / "best" / "model.safetensors"), "remove best/ to use last/")
    assert not preds.exists()
    shutil.rmtree(copy / "best")
    (copy / "best").symlink_to(tmp_path / "gone", target_is_directory=True)
    assert main(["predict", "--run", str(copy), "--data-root", str(root), "--out", str(preds)]) == 2
    _one_line(capsys, "broken link")
    shutil.rmtree(copy / "last")
    (copy / "best").unlink()
    assert main(["predict", "--run", str(copy), "--data-root", str(root), "--out", str(preds)]) == 2   # no checkpoint
