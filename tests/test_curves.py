"""Learning curves from run logs: iterations and seconds summed over stages and resumes, the plateau rule, and
`qad viz learning`."""

from __future__ import annotations

import json

import pytest

from qad.errors import DataError
from qad.train.curves import learning_curve, plateau


def _log(path, records):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def _val(it, sr, spl=None):
    return {"iter": it, "val_unseen/sr": sr, "val_unseen/spl": sr if spl is None else spl, "val_seen/sr": 99.0}


def test_a_resumed_run_counts_the_seconds_it_trained_and_a_distillation_adds_its_stages(tmp_path):
    run = tmp_path / "run"
    _log(run / "log.jsonl", [
        {"iter": 10, "loss": 1.0, "elapsed": 5.0}, _val(10, 20.0),
        {"iter": 20, "loss": 1.0, "elapsed": 10.0}, _val(20, 30.0),
        {"iter": 30, "loss": 1.0, "elapsed": 4.0}, _val(30, 25.0),     # resumed at 20: its clock restarted
    ])
    curve = learning_curve(run)
    assert [(p.iter, p.seconds) for p in curve] == [(10, 5.0), (20, 10.0), (30, 14.0)]
    assert curve[0].values == {"val_unseen/sr": 20.0, "val_unseen/spl": 20.0}     # only the prefix's metrics
    student = tmp_path / "student"
    _log(student / "pretrain" / "log.jsonl", [{"iter": 5, "loss": 2.0, "elapsed": 3.0}, _val(5, 10.0)])
    _log(student / "finetune" / "log.jsonl", [{"iter": 10, "loss": 1.0, "elapsed": 8.0}, _val(10, 40.0)])
    assert [(p.iter, p.seconds) for p in learning_curve(student)] == [(5, 3.0), (15, 11.0)]
    shipped = tmp_path / "shipped"                                    # a shipped student: finetune log as its own
    _log(shipped / "pretrain" / "log.jsonl", [{"iter": 5, "loss": 2.0, "elapsed": 3.0}, _val(5, 10.0)])
    _log(shipped / "log.jsonl", [{"iter": 10, "loss": 1.0, "elapsed": 8.0}, _val(10, 40.0)])
    assert [(p.iter, p.seconds) for p in learning_curve(shipped)] == [(5, 3.0), (15, 11.0)]
    with pytest.raises(DataError, match="not a training run folder"):
        learning_curve(tmp_path / "nothing")


def test_a_run_started_from_another_continues_its_curve_from_the_checkpoint_it_took(tmp_path, capsys):
    first = tmp_path / "first"
    _log(first / "log.jsonl", [
        {"iter": 10, "loss": 1.0, "elapsed": 5.0}, _val(10, 20.0),
        {"iter": 20, "loss": 1.0, "elapsed": 10.0}, _val(20, 30.0),
        {"iter": 30, "loss": 1.0, "elapsed": 15.0}, _val(30, 25.0),   # after best/: not in the second's weights
    ])
    (first / "run.json").write_text(json.dumps({"stage": "train", "init": None}))
    (first / "best").mkdir()
    (first / "best" / "trainer_state.json").write_text(json.dumps({"iter": 20}))
    second = tmp_path / "second"
    _log(second / "log.jsonl", [{"iter": 10, "loss": 1.0, "elapsed": 4.0}, _val(10, 35.0)])
    (second / "run.json").write_text(json.dumps({"stage": "train", "init": str(first)}))
    assert [(p.iter, p.seconds, p.values["val_unseen/sr"]) for p in learning_curve(second)] == [
        (10, 5.0, 20.0), (20, 10.0, 30.0), (30, 14.0, 35.0)]
    (second / "run.json").write_text(json.dumps({"stage": "train", "init": str(first / "best")}))
    assert [p.iter for p in learning_curve(second)] == [10, 20, 30]   # the checkpoint folder named itself
    (second / "run.json").write_text(json.dumps({"stage": "train", "init": None}))
    assert [p.iter for p in learning_curve(second)] == [10]
    capsys.readouterr()
    (first / "run.json").unlink()                                      # the source's record gone: said, not hidden
    (second / "run.json").write_text(json.dumps({"stage": "train", "init": str(first)}))
    assert [p.iter for p in learning_curve(second)] == [10]
    err = capsys.readouterr().err
    assert f"started from {first}" in err and "starts at its own first iteration" in err


def test_the_plateau_is_the_first_best_by_the_keys_in_order_and_needs_patience_after_it(tmp_path):
    run = tmp_path / "run"
    _log(run / "log.jsonl", [_val(1, 10.0), _val(2, 30.0, 20.0), _val(3, 40.0, 20.0), _val(4, 35.0, 25.0),
                             _val(5, 50.0, 25.0), _val(6, 20.0), _val(7, 60.0, 10.0)])
    curve = learning_curve(run)
    top = plateau(curve, ("val_unseen/spl", "val_unseen/sr"), patience=2)
    assert (top.iter, top.validations_after, top.reached) == (5, 2, True)   # SPL 25 ties: SR 50 decides
    assert plateau(curve, ("val_unseen/spl", "val_unseen/sr"), patience=3).reached is False
    assert plateau(curve, ("val_unseen/sr",), patience=1).iter == 7
    with pytest.raises(DataError, match="no validation logged val_unseen/ndtw"):
        plateau(curve, ("val_unseen/ndtw",), 1)


def test_viz_learning_draws_the_runs_and_names_each_plateau(tmp_path, capsys):
    from qad.cli import main

    a, b = tmp_path / "a", tmp_path / "b"
    _log(a / "log.jsonl", [{"iter": 1, "elapsed": 60.0}, _val(1, 10.0), {"iter": 2, "elapsed": 120.0}, _val(2, 20.0)])
    _log(b / "log.jsonl", [{"iter": 1, "elapsed": 30.0}, _val(1, 30.0), {"iter": 2, "elapsed": 60.0}, _val(2, 5.0)])
    out = tmp_path / "curves.png"
    assert main(["viz", "learning", "--run", f"alone={a}", "--run", f"distilled={b}", "--patience", "1",
                 "--out", str(out)]) == 0
    said = capsys.readouterr().out.splitlines()
    assert said[0] == "alone: best val_unseen/sr 20.00 at iteration 2 (2.0 training minutes); no plateau yet " \
                      "(0 validations after the best)"
    assert said[1] == "distilled: best val_unseen/sr 30.00 at iteration 1 (0.5 training minutes); plateau"
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["viz", "learning", "--run", str(a), "--out", str(tmp_path / "x.png")]) == 2
    assert "LABEL=RUN_DIR" in capsys.readouterr().err and not (tmp_path / "x.png").exists()
