"""The generic trainer on the toy stage: exact resume after SIGKILL, Ctrl-C / SIGTERM checkpoints,
atomic checkpoint files, the NaN guard, run-folder refusals, and torchrun with gloo.

Runs that must be killed or signalled are real subprocesses (`RUNNER` below: the CLI with the toy
stage's step patched to pause, or torch.save patched to die half-way through a checkpoint).
"""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from ponymitsuba.cli import main
from ponymitsuba.config import apply_overrides, to_dict
from ponymitsuba.errors import InputError
from ponymitsuba.train import toy
from ponymitsuba.train.checkpoint import load_checkpoint
from ponymitsuba.train.distributed import RanksDisagreeError, check_checksums_agree, parameter_checksum
from ponymitsuba.train.task import StepOutput, preset
from ponymitsuba.train.trainer import NonFiniteLossError, StepOrder, collate_items, render_seed, train

BIN = Path(sys.executable).parent
# The reference run: 20 steps, checkpoints at 5, 10, 15, 20 (the newest two kept), every step logged.
SETTINGS = ["trainer.steps=20", "trainer.batch_clips=4", "trainer.checkpoint_every=5", "trainer.keep_checkpoints=2",
            "trainer.log_every=1", "trainer.image_every=5", "trainer.eval_every=5"]
SET_ARGS = [arg for s in SETTINGS for arg in ("--set", s)]

RUNNER = r'''
"""`ponymitsuba ARGS` with the toy step patched: pause:SECONDS at step AT (inf: for ever), or die-writing
(SIGKILL half-way through writing the checkpoint of step AT). MARKER is written when it happens."""
import io, os, signal, sys, time
from pathlib import Path
import torch
from ponymitsuba.train import toy

mode, at, marker, argv = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3]), sys.argv[4:]
original_step, original_save = toy.ToyTask.step, torch.save

def step(self, model, batch, step, render_seed, want_images):
    if mode.startswith("pause") and step == at:
        marker.write_text("paused")
        end = time.monotonic() + float(mode.split(":")[1])
        while time.monotonic() < end:  # a signal handler returning does not end the pause
            time.sleep(0.02)
    return original_step(self, model, batch, step, render_seed, want_images)

def save(obj, f, *args, **kwargs):
    if mode == "die-writing" and isinstance(obj, dict) and obj.get("step") == at:
        buffer = io.BytesIO()
        original_save(obj, buffer, *args, **kwargs)
        f.write(buffer.getvalue()[: len(buffer.getvalue()) // 2])
        f.flush()
        marker.write_text(f.name)
        os.kill(os.getpid(), signal.SIGKILL)
    return original_save(obj, f, *args, **kwargs)

toy.ToyTask.step = step
torch.save = save
from ponymitsuba.cli import main
sys.exit(main(argv))
'''


def toy_config(*extra):
    return apply_overrides(preset("toy"), SETTINGS + list(extra))


def read_jsonl(path):
    return [json.loads(line) for line in Path(path).read_text().splitlines()]


def assert_same_curve(got, expected):
    assert [r["step"] for r in got] == [r["step"] for r in expected]
    for g, e in zip(got, expected):
        assert math.isclose(g["loss"], e["loss"], rel_tol=1e-6, abs_tol=1e-9), (g, e)
        assert g["scalars"].keys() == e["scalars"].keys()
        for key in e["scalars"]:
            assert math.isclose(g["scalars"][key], e["scalars"][key], rel_tol=1e-6, abs_tol=1e-9), (key, g, e)


def assert_same_weights(run_a, run_b):
    a = load_checkpoint(Path(run_a) / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(Path(run_b) / "checkpoints" / "last.pt")["model"]
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-6, atol=1e-7)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted 20-step run (in this process)."""
    run = tmp_path_factory.mktemp("reference") / "run"
    summary = train(toy_config(), None, run, show_progress=False)
    return run, summary


@pytest.fixture(scope="module")
def runner(tmp_path_factory):
    path = tmp_path_factory.mktemp("runner") / "runner.py"
    path.write_text(RUNNER)
    return path


def start_runner(runner, mode, at, marker, run):
    argv = ["train", "--config", "toy", *SET_ARGS, "--out", str(run), "--quiet"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, str(runner), mode, str(at), str(marker), *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def wait_for(marker, process, timeout=60.0):
    deadline = time.monotonic() + timeout
    while not marker.exists():
        if process.poll() is not None:
            pytest.fail(f"the run ended (rc {process.returncode}) before reaching the marker:\n{process.stderr.read()}")
        if time.monotonic() > deadline:
            process.kill()
            pytest.fail("the run did not reach the marker in time")
        time.sleep(0.01)


def test_reference_run_writes_the_run_folder(reference):
    run, summary = reference
    assert summary["final_step"] == 20 and summary["start_step"] == 0 and summary["interrupted"] is None
    assert json.loads((run / "config.json").read_text()) == to_dict(toy_config())
    losses = read_jsonl(run / "losses.jsonl")
    assert [r["step"] for r in losses] == list(range(20))
    evals = read_jsonl(run / "eval.jsonl")
    assert [r["step"] for r in evals] == [5, 10, 15, 20]
    assert evals[-1]["metrics"]["mse"] < 0.5 * evals[0]["metrics"]["mse"]  # it does learn
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["last.pt", "step_0000015.pt", "step_0000020.pt"]
    last = load_checkpoint(run / "checkpoints" / "last.pt")
    assert last["step"] == 20 and last["config"] == to_dict(toy_config()) and len(last["rng"]) == 1
    assert "state" in last["optimiser"] and last["optimiser"]["state"]
    ranks = json.loads((run / "ranks.json").read_text())
    assert [r["checksum"] for r in ranks] == [summary["checksum"]]
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run / "tensorboard"), size_guidance={"scalars": 0, "images": 0})
    events.Reload()
    assert [e.step for e in events.Scalars("train/loss")] == list(range(20))
    assert [e.step for e in events.Scalars("eval/mse")] == [5, 10, 15, 20]
    assert [e.step for e in events.Images("images/prediction_vs_target")] == [0, 5, 10, 15]


def test_sigkilled_run_resumes_on_the_uninterrupted_curve(reference, runner, tmp_path):
    ref_run, _ = reference
    run, marker = tmp_path / "run", tmp_path / "paused"
    process = start_runner(runner, "pause:inf", 13, marker, run)
    wait_for(marker, process)
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=30)
    # Killed inside step 13: the newest checkpoint is step 10, losses.jsonl runs on to step 12.
    assert [r["step"] for r in read_jsonl(run / "losses.jsonl")] == list(range(13))
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 10

    assert main(["train", "--out", str(run), "--resume", "--quiet"]) == 0  # the config comes from RUN/config.json
    assert_same_curve(read_jsonl(run / "losses.jsonl"), read_jsonl(ref_run / "losses.jsonl"))
    got_eval, ref_eval = read_jsonl(run / "eval.jsonl"), read_jsonl(ref_run / "eval.jsonl")
    assert [r["step"] for r in got_eval] == [5, 10, 15, 20]
    for g, e in zip(got_eval, ref_eval):
        assert math.isclose(g["metrics"]["mse"], e["metrics"]["mse"], rel_tol=1e-6)
    assert_same_weights(run, ref_run)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run / "tensorboard"), size_guidance={"scalars": 0})
    events.Reload()
    assert [e.step for e in events.Scalars("train/loss")] == list(range(20))  # one curve, no doubled steps


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_saves_a_checkpoint_and_exits_cleanly(signum, reference, runner, tmp_path):
    ref_run, _ = reference
    run, marker = tmp_path / "run", tmp_path / "paused"
    process = start_runner(runner, "pause:1.0", 7, marker, run)
    wait_for(marker, process)
    process.send_signal(signum)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 128 + signum, stderr
    assert "Traceback" not in stderr and f"stopped by {signal.Signals(signum).name} after step 7" in stderr
    assert f"ponymitsuba train --out {run} --resume" in stderr
    # Steps 0-6 done; step 7's forward pass was finished but its update not applied.
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 7
    assert (run / "checkpoints" / "step_0000007.pt").is_file()
    assert [r["step"] for r in read_jsonl(run / "losses.jsonl")] == list(range(7))
    assert main(["train", "--out", str(run), "--resume", "--quiet"]) == 0
    assert_same_curve(read_jsonl(run / "losses.jsonl"), read_jsonl(ref_run / "losses.jsonl"))
    assert_same_weights(run, ref_run)


def test_kill_during_checkpoint_write_leaves_last_pt_loadable(reference, runner, tmp_path):
    run, marker = tmp_path / "run", tmp_path / "died"
    process = start_runner(runner, "die-writing", 10, marker, run)
    process.communicate(timeout=60)
    assert process.returncode == -signal.SIGKILL and marker.exists()
    half_written = Path(marker.read_text())
    assert half_written.exists() and half_written.name.startswith(".step_0000010.")  # it did die mid-write
    with pytest.raises(InputError, match="cannot read the checkpoint"):
        load_checkpoint(half_written)
    assert not (run / "checkpoints" / "step_0000010.pt").exists()
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 5
    assert main(["train", "--out", str(run), "--resume", "--quiet"]) == 0
    assert not half_written.exists()  # the resumed run cleared the temporary
    assert_same_curve(read_jsonl(run / "losses.jsonl"), read_jsonl(reference[0] / "losses.jsonl"))


def test_nan_loss_stops_with_the_step_and_terms_and_keeps_the_last_checkpoint(tmp_path, monkeypatch, capsys):
    original = toy.ToyTask.step

    def step(self, model, batch, step, render_seed, want_images):
        out = original(self, model, batch, step, render_seed, want_images)
        if step == 6:
            return StepOutput(loss=out.loss * float("nan"), scalars={"mse": float("nan"), "prior": 0.25})
        return out

    monkeypatch.setattr(toy.ToyTask, "step", step)
    run = tmp_path / "run"
    assert main(["train", "--config", "toy", *SET_ARGS, "--set", "trainer.checkpoint_every=4", "--out", str(run), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "non-finite loss at step 6" in err and "mse=nan" in err and "prior=0.25" in err
    assert "step_0000004.pt" in err and "is kept" in err
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 4
    assert [r["step"] for r in read_jsonl(run / "losses.jsonl")] == list(range(6))


def test_nan_gradient_is_caught_too(tmp_path, monkeypatch):
    original = toy.ToyTask.step

    def step(self, model, batch, step, render_seed, want_images):
        out = original(self, model, batch, step, render_seed, want_images)
        return StepOutput(loss=out.loss + (out.loss * 0).sqrt(), scalars=out.scalars)  # value finite, gradient NaN

    monkeypatch.setattr(toy.ToyTask, "step", step)
    with pytest.raises(NonFiniteLossError, match=r"non-finite gradient at step 0 .*no checkpoint was written yet"):
        train(toy_config(), None, tmp_path / "run", show_progress=False)


def _nan_gradient_at(monkeypatch, bad_steps):
    """Patch the toy step so that the steps in `bad_steps` have a finite loss and a NaN gradient."""
    original = toy.ToyTask.step

    def step(self, model, batch, step, render_seed, want_images):
        out = original(self, model, batch, step, render_seed, want_images)
        if step in bad_steps:
            return StepOutput(loss=out.loss + (out.loss * 0).sqrt(), scalars=out.scalars)
        return out

    monkeypatch.setattr(toy.ToyTask, "step", step)


def test_bad_steps_up_to_max_bad_steps_are_skipped_counted_and_survive_a_resume(tmp_path, monkeypatch):
    _nan_gradient_at(monkeypatch, {3, 7})
    run = tmp_path / "run"
    parameters = {}
    first = train(toy_config("trainer.steps=5", "trainer.max_bad_steps=2", "trainer.checkpoint_every=1", "trainer.keep_checkpoints=10"),
                  None, run, show_progress=False)
    assert first["bad_steps"] == [3] and first["final_step"] == 5
    for s in (3, 4):
        parameters[s] = load_checkpoint(run / "checkpoints" / f"step_{s:07d}.pt")["model"]
    # the skipped step applied no update: the model after step 3 (4 steps done) equals the model after step 2
    assert all(torch.equal(parameters[3][k], parameters[4][k]) for k in parameters[3])
    records = read_jsonl(run / "losses.jsonl")
    assert [r["step"] for r in records] == list(range(5))
    assert records[3].get("skipped") is True and records[3]["grad_norm"] == "nan"
    assert all("skipped" not in r for i, r in enumerate(records) if i != 3)
    # the count is in the checkpoint: a resumed run may skip one more (step 7), and stops at the third (step 9)
    _nan_gradient_at(monkeypatch, {3, 7, 9})
    with pytest.raises(NonFiniteLossError, match=r"non-finite gradient at step 9 .*2 earlier step\(s\) were skipped \(trainer.max_bad_steps=2\)"):
        train(toy_config("trainer.steps=12", "trainer.max_bad_steps=2", "trainer.checkpoint_every=1", "trainer.keep_checkpoints=10"),
              None, run, resume=True, show_progress=False)
    assert load_checkpoint(run / "checkpoints" / "last.pt")["bad_steps"] == [3, 7]


def test_max_bad_steps_zero_stops_at_the_first_and_negative_is_refused(tmp_path, monkeypatch):
    _nan_gradient_at(monkeypatch, {1})
    with pytest.raises(NonFiniteLossError, match=r"non-finite gradient at step 1 \(gradient norm nan"):
        train(toy_config("trainer.steps=3"), None, tmp_path / "run", show_progress=False)
    with pytest.raises(InputError, match="trainer.max_bad_steps must be >= 0"):
        train(toy_config("trainer.max_bad_steps=-1"), None, tmp_path / "run2", show_progress=False)


def test_run_folder_of_another_config_is_refused(tmp_path):
    run = tmp_path / "run"
    first = train(toy_config("trainer.steps=2", "trainer.checkpoint_every=1"), None, run, show_progress=False)
    with pytest.raises(InputError, match=r"another config \(differing: model.dropout\).*--overwrite"):
        train(toy_config("trainer.steps=2", "trainer.checkpoint_every=1", "model.dropout=0.2"), None, run, show_progress=False)
    with pytest.raises(InputError, match=r"already holds a run of this config; pass --resume"):
        train(toy_config("trainer.steps=2", "trainer.checkpoint_every=1"), None, run, show_progress=False)
    with pytest.raises(InputError, match=r"--resume: .*model.dropout: 0.1 in the run, 0.2 now; trainer.lr: 0.003 in the run, 0.01 now"):
        train(toy_config("trainer.steps=2", "trainer.checkpoint_every=1", "trainer.lr=0.01", "model.dropout=0.2"), None, run,
              resume=True, show_progress=False)
    longer = train(toy_config("trainer.steps=3", "trainer.checkpoint_every=1"), None, run, resume=True, show_progress=False)
    assert longer["start_step"] == 2 and longer["final_step"] == 3  # only trainer.steps changed: allowed
    again = train(toy_config("trainer.steps=2", "model.dropout=0.2"), None, run, show_progress=False, overwrite=True)
    assert again["start_step"] == 0 and json.loads((run / "config.json").read_text())["model"]["dropout"] == 0.2
    assert first["checksum"] != again["checksum"]

    with pytest.raises(InputError, match=r"--resume: no training run here"):
        train(toy_config(), None, tmp_path / "empty", resume=True, show_progress=False)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="holds no training run; pass --overwrite"):
        train(toy_config(), None, other, show_progress=False)
    # A run that stopped before its first checkpoint: nothing to resume from, but it may start again.
    early = tmp_path / "early"
    early.mkdir()
    (early / "config.json").write_text(json.dumps(to_dict(toy_config())))
    with pytest.raises(InputError, match=r"--resume: the run has no checkpoint"):
        train(toy_config(), None, early, resume=True, show_progress=False)
    assert train(toy_config(), None, early, show_progress=False)["final_step"] == 20


def test_step_order_is_deterministic_disjoint_and_resumable():
    n, batch = 10, 3
    whole = StepOrder(n, batch * 2, seed=5, start_step=0, stop_step=8)
    ranks = [StepOrder(n, batch, seed=5, start_step=0, stop_step=8, rank=r, world_size=2) for r in range(2)]
    for step in range(8):
        shares = [r.indices(step) for r in ranks]
        assert shares[0] + shares[1] == whole.indices(step)  # the ranks split one step's clips
    stream = [i for step in range(10) for i in StepOrder(n, 2, 5, 0, 10).indices(step)]
    assert sorted(stream[:10]) == list(range(n)) and sorted(stream[10:]) == list(range(n))  # epochs are permutations
    assert stream[:10] != stream[10:]  # ... and differ
    assert list(StepOrder(n, 2, 5, start_step=3, stop_step=5)) == [StepOrder(n, 2, 5, 0, 5).indices(s) for s in (3, 4)]
    assert StepOrder(n, 2, 6, 0, 1).indices(0) != StepOrder(n, 2, 5, 0, 1).indices(0)


def test_render_seed_and_collate():
    seeds = {render_seed(0, step, rank) for step in range(100) for rank in range(4)}
    assert len(seeds) == 400 and all(0 <= s < 2**31 for s in seeds)
    assert render_seed(3, 7, 1) == render_seed(3, 7, 1) != render_seed(4, 7, 1)
    batch = collate_items([{"x": torch.zeros(2), "name": "a"}, {"x": torch.ones(2), "name": "b"}])
    assert batch["x"].shape == (2, 2) and batch["name"] == ["a", "b"]
    with pytest.raises(InputError, match="'x' tensors differ in shape"):
        collate_items([{"x": torch.zeros(2)}, {"x": torch.zeros(3)}])


def test_checksum_sees_any_change_of_any_weight():
    torch.manual_seed(0)
    model = toy.ToyTask(preset("toy")).build_model()
    before = parameter_checksum(model)
    assert parameter_checksum(model) == before
    with torch.no_grad():
        weight = model[0].weight
        weight[0, 0] = torch.nextafter(weight[0, 0], torch.tensor(math.inf))  # one ulp
    after = parameter_checksum(model)
    assert after != before
    check_checksums_agree([after, after])
    with pytest.raises(RanksDisagreeError, match=r"rank\(s\) \[1\]"):
        check_checksums_agree([after, before])


def test_torchrun_two_ranks_match_one_process_with_the_whole_batch(tmp_path):
    # No dropout and no input noise: the 2 x 4 clips of a step are then exactly the 8 clips one
    # process sees, and DDP's averaged gradient is the whole batch's.
    settings = ["trainer.steps=2", "trainer.checkpoint_every=1", "trainer.eval_every=0", "model.dropout=0", "data.input_noise=0"]
    run = tmp_path / "ddp"
    command = [str(BIN / "torchrun"), "--standalone", "--nproc_per_node", "2", str(BIN / "ponymitsuba"), "train", "--config", "toy",
               "--out", str(run), "--quiet", *[a for s in settings + ["trainer.batch_clips=4"] for a in ("--set", s)]]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0, result.stderr[-3000:]
    ranks = json.loads((run / "ranks.json").read_text())
    assert [r["rank"] for r in ranks] == [0, 1] and ranks[0]["pid"] != ranks[1]["pid"]
    assert ranks[0]["checksum"] == ranks[1]["checksum"]
    assert "2 process(es)" in result.stdout and result.stdout.count("train: toy") == 1  # rank 0 alone reports
    single = train(apply_overrides(preset("toy"), settings + ["trainer.batch_clips=8"]), None, tmp_path / "single", show_progress=False)
    assert single["world_size"] == 1
    ddp_losses, single_losses = read_jsonl(run / "losses.jsonl"), read_jsonl(tmp_path / "single" / "losses.jsonl")
    assert [r["step"] for r in ddp_losses] == [0, 1]
    for d, s in zip(ddp_losses, single_losses):
        assert math.isclose(d["loss"], s["loss"], rel_tol=1e-5)
    assert_same_weights(run, tmp_path / "single")
