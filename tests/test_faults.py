"""Fault injection for training runs: each test checks what survives on disk, not only the exit code.

A checkpoint save killed at each of its renames, replaces, links and file writes; SIGTERM mid-run then --resume;
two runs on one directory; a stale lock; NaN/inf in the loss, the gradients, the logits and the weights;
log.jsonl trimmed on resume; an unwritable or file --out; corrupt checkpoint files on --resume; a batch larger
than the training split.
"""

from __future__ import annotations

import builtins
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from qad.cli import main
from qad.errors import DataError, RunFault
from qad.models import Navigator, get_config
from qad.train import checkpoint
from qad.train.checkpoint import load_checkpoint, recover_checkpoints, save_checkpoint
from qad.train.config import TrainConfig
from qad.train.data import load_data
from qad.train.rundir import RunLock
from qad.train.trainer import Trainer, seed_everything

TINY = dict(hidden_size=32, num_heads=2, text_layers=1, pano_layers=1, nqg_layers=1, iqa_layers=1,
            num_local_queries=4, num_global_queries=4, text_init=False)


def tiny_model() -> Navigator:
    torch.manual_seed(0)
    return Navigator(get_config("student", **TINY))


def _config(**kw) -> TrainConfig:
    base = dict(iters=6, batch_size=3, lr=1e-3, warmup_iters=2, val_every=0, log_every=1, train_alg="imitation",
                max_steps=6)
    return TrainConfig(**{**base, **kw})


@pytest.fixture
def data(tiny_root):
    return load_data(tiny_root, "r2r", ["train", "val_seen", "val_unseen"])


def _files(folder: Path) -> dict[str, bytes]:
    """Every file of a checkpoint folder (through its link), by name."""
    return {p.name: p.read_bytes() for p in sorted(Path(folder).iterdir())}


def _leftovers(run: Path) -> list[str]:
    """Names a finished save must not leave: temp folders/links, versions no link names."""
    named = {os.readlink(run / n) for n in ("last", "best") if (run / n).is_symlink()}
    odd = [p.name for p in run.iterdir() if p.name.startswith(".") and p.name not in (".ckpt", ".lock")]
    store = run / ".ckpt"
    if store.is_dir():
        odd += [f".ckpt/{p.name}" for p in store.iterdir() if f".ckpt/{p.name}" not in named]
    return odd


# ------------------------------------------------------------------------------------------ crash-safe save
class _Kill(BaseException):
    """A fault injected into a save (BaseException: nothing may swallow it)."""


class _Injector:
    """Raise ``_Kill`` at the k-th rename/replace/link/symlink/file opened for writing; ``hard`` also disables the
    save's own cleanup, as a SIGKILL would."""

    def __init__(self, monkeypatch, k: int, hard: bool):
        self.k, self.calls, self.fired = k, 0, False
        for name in ("replace", "rename", "link", "symlink"):
            monkeypatch.setattr(os, name, self._wrap(getattr(os, name)))
        real_open = builtins.open

        def opening(file, mode="r", *a, **kw):
            if any(c in mode for c in "wax+"):
                self._tick()
            return real_open(file, mode, *a, **kw)

        monkeypatch.setattr(builtins, "open", opening)
        if hard:                              # once killed, no cleanup of that save runs
            discard = checkpoint._discard
            monkeypatch.setattr(checkpoint, "_discard", lambda path: None if self.fired else discard(path))

    def _tick(self):
        self.calls += 1
        if self.calls == self.k:
            self.fired = True
            raise _Kill(f"injected at call {self.k}")

    def _wrap(self, fn):
        def wrapped(*a, **kw):
            self._tick()
            return fn(*a, **kw)
        return wrapped


def _checkpoint(model, it: int):
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    for p in model.parameters():
        p.grad = torch.full_like(p, 0.01 * it)
    opt.step()
    state = {"iter": it, "sampler": {"epoch": 0, "pos": it}, "scheduler": {}, "best": None}
    return opt, state


class _Small(torch.nn.Module):
    """A stand-in with the navigator's save_pretrained (a checkpoint is files: no need for 14M weights here)."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.lin = torch.nn.Linear(4, 3)
        self.config = type("Config", (), {"to_json": staticmethod(lambda: "{}")})()

    def save_pretrained(self, folder):
        from qad.models.io import save_pretrained

        save_pretrained(self, folder)


def _put(model, weights: dict) -> None:
    with torch.no_grad():
        for name, p in model.state_dict().items():
            p.copy_(weights[name])


def _loads_as(run: Path, name: str, versions: dict[int, dict]) -> int:
    """The iteration of the checkpoint ``run/name``, checking that it loads and equals the one saved then."""
    tensors = load_file(str(run / name / "model.safetensors"))
    assert (run / name / "config.json").read_text() == "{}"
    state, _ = load_checkpoint(run / name, restore_rng=False)
    it = state["iter"]
    assert it in versions, it
    assert tensors.keys() == versions[it].keys()
    for k, v in tensors.items():
        assert torch.equal(v, versions[it][k]), (name, it, k)
    return it


@pytest.mark.parametrize("hard", [False, True], ids=["exception", "kill"])
@pytest.mark.parametrize("shared", [False, True], ids=["copy", "hardlinked-best"])
def test_a_save_killed_at_any_step_leaves_the_old_or_the_new_checkpoint(tmp_path, monkeypatch, hard, shared):
    model = _Small()
    weights = {}
    run = tmp_path / "run"
    opt, state = _checkpoint(model, 1)
    save_checkpoint(run / "last", model, opt, state)                 # the old last/
    weights[1] = {k: v.clone() for k, v in model.state_dict().items()}
    opt, state = _checkpoint(model, 2)
    weights[2] = {k: v.clone() for k, v in model.state_dict().items()}
    save_checkpoint(run / "best", model, None, state)                # best/ holds the new weights
    best_before = _files(run / "best")
    seen, k = set(), 0
    while True:
        k += 1
        with monkeypatch.context() as m:
            inject = _Injector(m, k, hard)
            try:
                save_checkpoint(run / "last", model, opt, state, same_weights_as=run / "best" if shared else None)
            except _Kill:
                pass
        # at this instant, killed or not: last/ is the old or the new checkpoint, best/ untouched
        seen.add(_loads_as(run, "last", weights))
        assert _files(run / "best") == best_before
        assert _loads_as(run, "best", weights) == 2
        if not inject.fired:
            break
        # the next start repairs what the kill left; the next save works
        recover_checkpoints(run)
        assert _leftovers(run) == [], (k, _leftovers(run))
        assert _loads_as(run, "last", weights) in (1, 2)
        _put(model, weights[1])                 # back to the old last/ for the next k
        save_checkpoint(run / "last", model, opt, dict(state, iter=1))
        _put(model, weights[2])
        assert _loads_as(run, "last", weights) == 1 and _leftovers(run) == []
    assert k > (7 if shared else 8)               # every write, rename and link of one save was hit
    assert seen == {1, 2}                         # kills before the swap keep the old, after it the new
    assert _leftovers(run) == []
    if shared:
        assert (run / "last" / "model.safetensors").stat().st_ino == (run / "best" / "model.safetensors").stat().st_ino


def test_a_pre_symlink_run_killed_between_its_renames_is_recovered(tmp_path):
    """The old scheme's leftovers: no last/, the new copy in .last.tmp<pid>, the old one in .last.old<pid>."""
    model = _Small()
    run = tmp_path / "run"
    opt, state = _checkpoint(model, 3)
    save_checkpoint(run / "last", model, opt, state)
    target = run / os.readlink(run / "last")
    (run / "last").unlink()
    os.rename(target, run / ".last.tmp123")
    (run / ".last.old123").mkdir()
    notes = recover_checkpoints(run)
    assert any("recovered" in n for n in notes)
    assert (run / "last").is_symlink() and load_checkpoint(run / "last", restore_rng=False)[0]["iter"] == 3
    assert _leftovers(run) == []


# ------------------------------------------------------------------------------------------ SIGTERM, resume
def _tiny_config_files(tmp_path: Path, **train) -> tuple[Path, Path]:
    model_cfg = tmp_path / "tiny.json"
    model_cfg.write_text(get_config("student", **TINY, dropout=0.0, feat_dropout=0.0).to_json())
    train_cfg = tmp_path / "train.json"
    train_cfg.write_text(json.dumps(dict(dict(batch_size=3, lr=1e-3, warmup_iters=2, val_every=0, log_every=1,
                                              train_alg="imitation", max_steps=6), **train)))
    return model_cfg, train_cfg


def _qad(args, **kw):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "qad", *map(str, args)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def _wait_for(path: Path, proc, timeout: float = 120.0) -> None:
    end = time.time() + timeout
    while not path.exists():
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.time() < end, f"{path} never appeared"
        time.sleep(0.05)


def _log_iters(run: Path) -> list[int]:
    return [r["iter"] for r in map(json.loads, (run / "log.jsonl").read_text().splitlines()) if "loss" in r]


def test_sigterm_mid_run_then_resume_gives_the_uninterrupted_weights(tiny_root, tmp_path):
    iters = 12
    model_cfg, train_cfg = _tiny_config_files(tmp_path, checkpoint_every=3)
    common = ["train", "--data-root", tiny_root, "--config", model_cfg, "--train-config", train_cfg,
              "--iters", iters, "--no-progress", "--alg", "imitation"]
    part = tmp_path / "part"
    proc = _qad([*common, "--out", part])
    _wait_for(part / "last" / "trainer_state.json", proc)
    proc.send_signal(signal.SIGTERM)                     # mid-run
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143 and "qad: terminated (SIGTERM)" in err, err[-2000:]
    assert "Traceback" not in err
    stopped = load_checkpoint(part / "last", restore_rng=False)[0]["iter"]
    assert 1 <= stopped < iters
    assert not (part / ".lock").exists()                 # released on the signal
    assert _leftovers(part) == []                        # no orphaned temp folders
    resumed = _qad(["train", "--resume", "--out", part, "--no-progress"])
    full = _qad([*common, "--out", tmp_path / "full"])   # the two run side by side
    for p in (resumed, full):
        out, err = p.communicate(timeout=180)
        assert p.returncode == 0, err[-2000:]
    a = load_file(str(tmp_path / "full" / "last" / "model.safetensors"))
    b = load_file(str(part / "last" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert _log_iters(part) == list(range(1, iters + 1))   # trimmed at the resume: no iteration twice


def test_a_second_run_on_the_same_directory_is_refused(tiny_root, tmp_path, capsys):
    iters = 8
    model_cfg, train_cfg = _tiny_config_files(tmp_path, checkpoint_every=4)
    args = ["train", "--data-root", tiny_root, "--config", model_cfg, "--train-config", train_cfg, "--iters", iters,
            "--no-progress", "--alg", "imitation", "--out", tmp_path / "run"]
    first = _qad(args)
    _wait_for(tmp_path / "run" / "train_config.json", first)
    lock = json.loads((tmp_path / "run" / ".lock").read_text())
    assert lock["pid"] == first.pid and lock["host"] == socket.gethostname()
    config_before = (tmp_path / "run" / "train_config.json").read_bytes()
    assert main([str(a) for a in args]) == 1
    assert first.poll() is None                          # it was refused while the first one ran
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"is in use by pid {first.pid} on host {socket.gethostname()}" in err
    _, ferr = first.communicate(timeout=180)
    assert first.returncode == 0, ferr[-2000:]
    # the first run's files are its own: config untouched, every iteration logged once, finished checkpoint
    assert (tmp_path / "run" / "train_config.json").read_bytes() == config_before
    assert _log_iters(tmp_path / "run") == list(range(1, iters + 1))
    assert load_checkpoint(tmp_path / "run" / "last", restore_rng=False)[0]["iter"] == iters
    assert not (tmp_path / "run" / ".lock").exists()


def test_a_stale_lock_is_taken_over_and_a_live_or_foreign_one_is_not(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    gone = subprocess.Popen(["true"])
    gone.wait()
    (run / ".lock").write_text(json.dumps({"pid": gone.pid, "host": socket.gethostname(), "started": "x"}))
    with RunLock(run):
        assert json.loads((run / ".lock").read_text())["pid"] == os.getpid()
        with pytest.raises(RunFault, match="already in use by this process"):
            RunLock(run).acquire()
    assert f"took over a stale lock of pid {gone.pid}" in capsys.readouterr().err
    assert not (run / ".lock").exists()                    # released at the end of the block
    with pytest.raises(ValueError):
        with RunLock(run):
            raise ValueError                                # released on an exception too
    assert not (run / ".lock").exists()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        (run / ".lock").write_text(json.dumps({"pid": live.pid, "host": socket.gethostname(), "started": "x"}))
        with pytest.raises(RunFault, match=f"in use by pid {live.pid}"):
            RunLock(run).acquire()
    finally:
        live.kill()
        live.wait()
    (run / ".lock").write_text(json.dumps({"pid": 1, "host": "elsewhere", "started": "x"}))
    with pytest.raises(RunFault, match="on host elsewhere"):
        RunLock(run).acquire()
    assert json.loads((run / ".lock").read_text())["host"] == "elsewhere"   # not ours to take


def test_distill_locks_its_whole_directory_before_any_work(tiny_root, tmp_path, capsys):
    out = tmp_path / "distilled"
    out.mkdir()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        (out / ".lock").write_text(json.dumps({"pid": live.pid, "host": socket.gethostname(), "started": "x"}))
        # the teacher does not exist: refused for the lock (exit 1), not for the teacher (exit 2)
        assert main(["distill", "--data-root", str(tiny_root), "--teacher", str(tmp_path / "no-teacher"),
                     "--out", str(out)]) == 1
    finally:
        live.kill()
        live.wait()
    assert f"is in use by pid {live.pid}" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == [".lock"]


# ------------------------------------------------------------------------------------------ NaN / inf
def _trainer(data, out, **kw):
    seed_everything(0)
    return Trainer(tiny_model(), _config(**kw), data, out, progress=False)


def test_nan_losses_skip_steps_and_k_in_a_row_stop_the_run_leaving_best_and_last(data, tmp_path):
    trainer = _trainer(data, tmp_path / "run", iters=12, val_every=2, val_max_episodes=2, max_nonfinite_steps=3)
    inner, snapshot = trainer.step_fn, {}

    def poisoned(batch, it):
        loss, logs = inner(batch, it)
        if it == 1 or it >= 4:                # one isolated NaN, then NaN for good
            if it == 4:
                snapshot.update(best=_files(tmp_path / "run" / "best"), last=_files(tmp_path / "run" / "last"),
                                weights={k: v.clone() for k, v in trainer.model.state_dict().items()})
            loss = loss * float("nan")
        return loss, logs

    trainer.step_fn = poisoned
    with pytest.raises(RunFault, match="3 non-finite steps in a row") as err:
        trainer.train()
    assert "best/ and last/ kept as they were" in str(err.value)
    assert trainer.iter == 7                  # iterations 5, 6, 7 skipped, then the stop
    assert _files(tmp_path / "run" / "best") == snapshot["best"]
    assert _files(tmp_path / "run" / "last") == snapshot["last"]
    for k, v in trainer.model.state_dict().items():   # skipped steps moved nothing
        assert torch.equal(v, snapshot["weights"][k]), k
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    skipped = [r for r in log if r.get("skipped")]
    assert [r["iter"] for r in skipped] == [2, 5, 6, 7]
    assert [r["nonfinite_steps"] for r in skipped] == [1, 2, 3, 4]
    # validations due right after a NaN (iterations 2 and 6) were left out: best/ is iteration 4's
    assert [r["iter"] for r in log if "not_validated_or_saved" in r] == [2, 6]
    assert load_checkpoint(tmp_path / "run" / "best", restore_rng=False)[0]["iter"] == 4
    assert trainer.scheduler.last_epoch == 3   # the scheduler stepped on the 3 good iterations only
    assert load_checkpoint(tmp_path / "run" / "last", restore_rng=False)[0]["nonfinite_steps"] == 1


def test_an_infinite_gradient_is_skipped_and_the_run_goes_on(data, tmp_path):
    trainer = _trainer(data, tmp_path / "run", iters=3)
    param = next(p for n, p in trainer.model.named_parameters() if n.endswith("weight"))
    inner, hooks = trainer.step_fn, []

    def step(batch, it):
        while hooks:
            hooks.pop().remove()
        if it == 1:
            hooks.append(param.register_hook(lambda g: torch.full_like(g, float("inf"))))
        return inner(batch, it)

    trainer.step_fn = step
    trainer.train()
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r.get("skipped") for r in log] == [None, "non-finite gradient norm", None]
    assert all(bool(torch.isfinite(p).all()) for p in trainer.model.parameters())
    assert load_checkpoint(tmp_path / "run" / "last", restore_rng=False)[0]["iter"] == 3


def test_nan_weights_under_dagger_stop_cleanly_and_are_never_saved_or_loaded(data, tmp_path):
    trainer = _trainer(data, tmp_path / "run", iters=6, train_alg="dagger", ml_weight=0.0, checkpoint_every=2,
                       max_nonfinite_steps=2)
    inner, before = trainer.step_fn, {}

    def step(batch, it):
        if it == 2:                           # after last/ of iteration 2: NaN into the weights
            before.update(last=_files(tmp_path / "run" / "last"))
            with torch.no_grad():
                next(trainer.model.parameters()).fill_(float("nan"))
        return inner(batch, it)

    trainer.step_fn = step
    with pytest.raises(RunFault, match="non-finite logits"):   # sampling from NaN: skipped, no torch traceback
        trainer.train()
    assert _files(tmp_path / "run" / "last") == before["last"]
    assert not (tmp_path / "run" / "best").exists()
    with pytest.raises(RunFault, match="non-finite"):          # a checkpoint of NaN weights is refused unwritten
        trainer.save("last")
    assert _files(tmp_path / "run" / "last") == before["last"] and _leftovers(tmp_path / "run") == []
    # NaN files written by other means are refused at load, naming the file and the tensor
    trainer.model.save_pretrained(tmp_path / "nan")
    name = next(iter(trainer.model.state_dict()))
    with pytest.raises(DataError, match=rf"nan/model.safetensors: non-finite .* tensor {name}"):
        Navigator.from_pretrained(tmp_path / "nan")
    moments = load_file(str(tmp_path / "run" / "last" / "optimizer.safetensors"))
    key = next(k for k in moments if k.startswith("state.") and moments[k].is_floating_point() and moments[k].ndim)
    moments[key] = torch.full_like(moments[key], float("inf"))
    from safetensors.torch import save_file

    bad = tmp_path / "badopt"
    bad.mkdir()
    save_file(moments, str(bad / "optimizer.safetensors"))
    (bad / "trainer_state.json").write_bytes((tmp_path / "run" / "last" / "trainer_state.json").read_bytes())
    with pytest.raises(DataError, match=rf"optimizer.safetensors: non-finite .* tensor {key}"):
        load_checkpoint(bad)


def test_the_cli_reports_a_diverged_run_in_one_line(tiny_root, tmp_path, capsys):
    model_cfg, train_cfg = _tiny_config_files(tmp_path)
    args = ["train", "--data-root", tiny_root, "--config", model_cfg, "--train-config", train_cfg, "--iters", 8,
            "--lr", 1e30, "--alg", "dagger", "--val-every", 4, "--val-max-episodes", 2, "--no-progress",
            "--out", tmp_path / "run"]
    assert main([str(a) for a in args]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "training diverged" in err[0], err
    assert not (tmp_path / "run" / "best").exists() and not (tmp_path / "run" / "last").exists()
    assert not (tmp_path / "run" / ".lock").exists()


# ------------------------------------------------------------------------------------------ log, outputs
def test_resume_trims_the_log_to_the_checkpoint(data, tmp_path):
    trainer = _trainer(data, tmp_path / "run", iters=6, checkpoint_every=2)
    inner = trainer.step_fn

    class Stop(Exception):
        pass

    def step(batch, it):
        if it == 5:
            raise Stop
        return inner(batch, it)

    trainer.step_fn = step
    with pytest.raises(Stop):
        trainer.train()
    log = tmp_path / "run" / "log.jsonl"
    with open(log, "a") as fh:
        fh.write('{"iter": 9, "lo')                      # a line cut short by a kill
    seed_everything(0)
    resumed = Trainer(Navigator.from_pretrained(tmp_path / "run" / "last"), _config(iters=6, checkpoint_every=2),
                      data, tmp_path / "run", progress=False, resume=True)
    assert resumed.iter == 4 and _log_iters(tmp_path / "run") == [1, 2, 3, 4]
    assert resumed._purge_step == 5                       # TensorBoard drops its later events too
    resumed.train()
    assert _log_iters(tmp_path / "run") == [1, 2, 3, 4, 5, 6]
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "run" / "tb"))
    acc.Reload()
    assert [e.step for e in acc.Scalars("loss")] == [1, 2, 3, 4, 5, 6]


def test_an_unwritable_or_file_out_fails_first_in_one_line(tiny_root, tmp_path, capsys, monkeypatch):
    afile = tmp_path / "afile"
    afile.write_text("x")
    listing = sorted(p.name for p in tmp_path.iterdir())
    cases = [["train", "--data-root", tiny_root, "--config", "student-small", "--out", afile],
             ["train", "--data-root", tiny_root, "--config", "student-small", "--out", afile / "run"],
             ["pretrain", "--data-root", tiny_root, "--config", "student-small", "--out", afile],
             ["distill", "--data-root", tiny_root, "--teacher", tmp_path / "no-teacher", "--out", afile],
             ["train", "--data-root", tiny_root, "--config", "student-small", "--out", "/proc/qad-run"]]
    for args in cases:
        assert main([str(a) for a in args]) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--out" in err[0] and str(args[-1]) in err[0], err
    assert afile.read_text() == "x" and sorted(p.name for p in tmp_path.iterdir() if p.name != "qad_cache") \
        == [n for n in listing if n != "qad_cache"]                  # nothing was created
    # predict: a directory or an unwritable --out is refused before any rollout (and leaves no temp file)
    import qad.eval.rollouts as rollouts_module

    monkeypatch.setattr(rollouts_module, "evaluate_split", lambda *a, **k: pytest.fail("rolled out"))
    (tmp_path / "adir").mkdir()
    for out in (tmp_path / "adir", afile / "preds.json"):
        assert main(["predict", "--run", str(tmp_path / "no-run"), "--data-root", str(tiny_root),
                     "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--out" in err[0], err
    assert list((tmp_path / "adir").iterdir()) == []


@pytest.mark.parametrize("damage", ["state-json", "state-keys", "optimizer"])
def test_a_corrupt_checkpoint_on_resume_is_one_line_exit_2(tiny_root, tmp_path, capsys, damage):
    model_cfg, train_cfg = _tiny_config_files(tmp_path, checkpoint_every=2)
    run = tmp_path / "run"
    args = ["train", "--data-root", tiny_root, "--config", model_cfg, "--train-config", train_cfg, "--iters", 4,
            "--no-progress", "--alg", "imitation", "--out", run]
    assert main([str(a) for a in args]) == 0
    capsys.readouterr()
    target = {"state-json": "trainer_state.json", "state-keys": "trainer_state.json",
              "optimizer": "optimizer.safetensors"}[damage]
    path = run / "last" / target
    path.write_text({"state-json": '{"iter": 4, "sampler"', "state-keys": '{"iter": 4}',
                     "optimizer": "not safetensors"}[damage])
    assert main(["train", "--resume", "--out", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and target in err[0] and "Traceback" not in err[0], err
    assert not (run / ".lock").exists()


def test_a_batch_larger_than_the_split_is_capped_and_recorded(data, tmp_path, capsys):
    trainer = _trainer(data, tmp_path / "run", iters=1, batch_size=100000)
    n = len(data.splits["train"])
    assert trainer.cfg.batch_size == n and trainer.sampler.batch_size == n
    assert f"batch size 100000 capped at {n}" in capsys.readouterr().err
    assert json.loads((tmp_path / "run" / "train_config.json").read_text())["batch_size"] == n
    trainer.train()
    assert load_checkpoint(tmp_path / "run" / "last", restore_rng=False)[0]["train_config"]["batch_size"] == n


# ------------------------------------------------------------------------------------------ memory
def test_a_batch_that_would_not_fit_is_refused_before_it_is_allocated(data, tmp_path, monkeypatch):
    """Two probe steps (2 and 4 episodes) measure the memory an episode takes; a batch whose step would exceed the
    available memory is refused in one line, and the probes leave weights, gradients and random state as they were."""
    from qad.errors import ConfigError
    from qad.train import memory

    monkeypatch.setattr(memory, "PROBE_SIZES", (2, 4))   # the tiny root has 9 training episodes
    trainer = _trainer(data, tmp_path / "run")
    weights = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    rng, gen = torch.get_rng_state(), trainer.gen.get_state()
    need = memory.check_batch_memory(trainer, 64)
    if need is None:
        pytest.skip("peak memory cannot be read on this system (/proc/self/status, clear_refs)")
    assert need > 0
    monkeypatch.setattr(memory, "available_bytes", lambda device: need // 2)
    with pytest.raises(ConfigError, match=r"batch size 64 needs about .* GiB .* use --batch-size \d+ or less"):
        memory.check_batch_memory(trainer, 64)
    assert memory.check_batch_memory(trainer, memory.PROBE_FROM - 1) is None     # small batches are not probed
    assert all(torch.equal(v, weights[k]) for k, v in trainer.model.state_dict().items())
    assert all(p.grad is None for p in trainer.model.parameters())
    assert torch.equal(torch.get_rng_state(), rng) and torch.equal(trainer.gen.get_state(), gen)


def test_qad_train_refuses_a_batch_that_would_not_fit_in_one_line(tiny_root, tmp_path, capsys, monkeypatch):
    from qad.train import memory

    monkeypatch.setattr(memory, "PROBE_FROM", 4)
    monkeypatch.setattr(memory, "PROBE_SIZES", (2, 4))
    monkeypatch.setattr(memory, "available_bytes", lambda device: 1)
    out = tmp_path / "run"
    code = main(["train", "--data-root", str(tiny_root), "--config", "student-small", "--iters", "2",
                 "--batch-size", "8", "--val-every", "0", "--no-progress", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "batch size 8 needs about" in err[0]
    assert not (out / "last").exists() and not (out / "best").exists()
