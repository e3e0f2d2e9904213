"""Stage 2 on a tiny stage-1 run: the CLI loop, the teacher cache, the losses' gradients, bad inputs."""

import json
import subprocess
import sys

import pytest
import torch

from ponymitsuba.config import apply_overrides
from ponymitsuba.errors import InputError
from ponymitsuba.train import stage2 as s2
from ponymitsuba.train.task import preset
from ponymitsuba.train.trainer import collate_items, train

RES = 64
FRAMES = 4


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """A tiny `render dataset` folder: 3 clips x 4 frames at 64 px."""
    from ponymitsuba.dataset.video import DatasetConfig, run_dataset

    out = tmp_path_factory.mktemp("stage2_data")
    run_dataset(DatasetConfig(clips=3, frames=FRAMES, resolution=RES, spp=2, seed=11), out, show_progress=False)
    return out


@pytest.fixture(scope="module")
def stage1_run(data_dir, tmp_path_factory):
    """A 2-step stage-1 quick run, shrunk (tests/test_stage1.py's sizes)."""
    cfg = apply_overrides(preset("quick"), [
        f"data.resolution={RES}", f"data.clip_length={FRAMES}", "data.heldout_clips=1", "trainer.steps=2", "trainer.batch_clips=1",
        "trainer.checkpoint_every=1", "trainer.eval_every=0", "trainer.image_every=0",
        "model.encoder.conv_channels=[8,8,16,16]", "model.encoder.feature_dim=8", "model.encoder.global_dim=16",
        "model.articulation.hidden=16", "model.articulation.pe_dim=8", "model.deformation.hidden=16", "model.viewpoint.hidden=16",
        "render.spp=2", "render.spp_grad=2", "render.silhouette_samples=1024", "refine.steps=5", "refine.targets=64",
        "hypotheses.proxy_targets=64",
    ])
    cfg.torch_threads = None
    run = tmp_path_factory.mktemp("stage1") / "run"
    train(cfg, data_dir, run, show_progress=False)
    return run


def small_stage2(stage1_run, *extra):
    cfg = apply_overrides(preset("stage2-quick"), [
        f"init={stage1_run}", f"model.frames={FRAMES}", "data.heldout_clips=1", "model.width=16", "model.layers=1",
        "model.feedforward=32", "trainer.steps=3", "trainer.batch_clips=2", "trainer.checkpoint_every=1", "trainer.eval_every=0",
        *extra,
    ])
    cfg.torch_threads = None
    return cfg


def test_stage2_quick_trains_three_steps_through_the_cli(stage1_run, data_dir, tmp_path):
    run = tmp_path / "run"
    overrides = [f"model.frames={FRAMES}", "data.heldout_clips=1", "model.width=16", "model.layers=1", "model.feedforward=32",
                 "trainer.steps=3", "trainer.batch_clips=2", "trainer.checkpoint_every=1", "teacher=network"]
    cmd = [sys.executable, "-m", "ponymitsuba", "train", "--config", "stage2-quick", "--init", str(stage1_run), "--data", str(data_dir),
           "--out", str(run), "--quiet"]
    for item in overrides:
        cmd += ["--set", item]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    losses = [json.loads(line) for line in (run / "losses.jsonl").read_text().splitlines()]
    assert [r["step"] for r in losses] == [0, 1, 2] and all("loss_teacher" in r["scalars"] and "loss_kl" in r["scalars"] for r in losses)
    config = json.loads((run / "config.json").read_text())
    assert config["stage"] == "stage2" and config["init"] == str(stage1_run.resolve())
    summary = json.loads((run / "summary.json").read_text())
    assert {"angle_error_deg", "mask_iou", "mask_iou_teacher"} <= set(summary["eval"])
    assert 0.0 <= summary["eval"]["mask_iou"] <= 1.0
    cached = list((run / "cache").glob("network-*/train/*.pt"))
    assert len(cached) == 2  # one record per training clip
    # a stage-2 run is no stage-1 run
    again = run_cli("train", "--config", "stage2-quick", "--init", run, "--data", data_dir, "--out", tmp_path / "run2", "--quiet",
                    "--set", "torch_threads=null")
    assert again.returncode == 2 and "is a checkpoint of stage 'stage2', not of stage 1" in again.stderr
    assert not (tmp_path / "run2").exists()


def test_teacher_records_hold_the_stage1_prediction(stage1_run, data_dir, tmp_path):
    task = s2.Stage2Task(small_stage2(stage1_run, "teacher=refined"))
    task.run_dir = tmp_path
    train_set, heldout = task.build_datasets(data_dir)
    record = train_set.records[0]
    frozen = task.frozen
    bones, dim = frozen.model.skeleton.num_bones, frozen.model.bone_features.out_dim
    assert record["features"].shape == (FRAMES, bones, dim) and record["teacher"].shape == (FRAMES, bones, 3)
    assert record["global"].shape == (FRAMES, frozen.model.config.encoder.global_dim)
    # refined: the refinement moved the bones away from the network's angles
    assert (record["teacher"] - record["network_angles"]).abs().max() > 1e-4
    # the cached pose re-renders the stage-1 prediction: posing with the teacher angles gives the refined mesh's frame count
    assert s2.posed_vertices(frozen, record, record["teacher"]).shape == (FRAMES, frozen.model.rest_vertices.shape[0], 3)
    # a second build reads the cache instead of computing it again
    calls = []
    original = s2.teacher_record
    s2.teacher_record = lambda *a, **k: calls.append(1) or original(*a, **k)
    try:
        again, _ = task.build_datasets(data_dir)
    finally:
        s2.teacher_record = original
    assert calls == [] and torch.equal(again.records[0]["teacher"], record["teacher"])


def test_teacher_and_kl_losses_train_the_vae(stage1_run, data_dir, tmp_path):
    torch.manual_seed(0)
    task = s2.Stage2Task(small_stage2(stage1_run, "teacher=network", "model.width=32", "model.feedforward=64"))
    task.run_dir = tmp_path
    train_set, _ = task.build_datasets(data_dir)
    for record in train_set.records:  # a teacher that articulates (the tiny stage-1 network barely does)
        record["teacher"] = torch.randn(record["teacher"].shape, generator=torch.Generator().manual_seed(len(record["sequence"]))) * 0.2
    model = task.build_model()
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    batch = collate_items([train_set[0], train_set[1]])
    first = None
    for step in range(80):
        out = task.step(model, batch, step, step, False)
        first = first if first is not None else out.scalars
        optimiser.zero_grad()
        out.loss.backward()
        optimiser.step()
    assert out.scalars["loss_teacher"] < 0.3 * first["loss_teacher"]
    assert out.scalars["angle_error_deg"] < 0.6 * first["angle_error_deg"]
    assert out.scalars["loss_kl"] > 0


def test_rendering_losses_switch_reaches_the_vae(stage1_run, data_dir, tmp_path):
    task = s2.Stage2Task(small_stage2(stage1_run, "teacher=network", "losses.render=1.0", "losses.teacher=0"))
    task.run_dir = tmp_path
    train_set, _ = task.build_datasets(data_dir)
    model = task.build_model()
    out = task.step(model, collate_items([train_set[0]]), 0, 7, False)
    assert "loss_render_mask" in out.scalars and torch.isfinite(out.loss)
    out.loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0


def test_bad_inputs_stop_with_clear_errors(stage1_run, data_dir, tmp_path):
    with pytest.raises(InputError, match="--init STAGE1_RUN"):
        s2.Stage2Task(apply_overrides(preset("stage2-quick"), []))
    empty = tmp_path / "empty_run"
    empty.mkdir()
    with pytest.raises(InputError, match="no stage-1 checkpoint"):
        s2.Stage2Task(apply_overrides(preset("stage2-quick"), [f"init={empty}"]))
    # a checkpoint whose weights belong to another config
    state = torch.load(stage1_run / "checkpoints" / "last.pt", weights_only=False)
    state["config"]["model"]["articulation"]["hidden"] = 24
    other = tmp_path / "other.pt"
    torch.save(state, other)
    with pytest.raises(InputError, match="do not fit its own config"):
        s2.Stage2Task(apply_overrides(preset("stage2-quick"), [f"init={other}"]))
    with pytest.raises(InputError, match="data.fit_dir"):
        task = s2.Stage2Task(small_stage2(stage1_run, "teacher=fit"))
        task.run_dir = tmp_path / "fit_run"
        task.build_datasets(data_dir)
    with pytest.raises(InputError, match="nothing would train"):
        s2.Stage2Task(small_stage2(stage1_run, "losses.teacher=0"))
    with pytest.raises(InputError, match="teacher must be one of"):
        s2.Stage2Task(small_stage2(stage1_run, "teacher=oracle"))


def test_fit_teacher_reads_poses_json(stage1_run, data_dir, tmp_path):
    from ponymitsuba.data.clips import sequence_folders

    folders = sequence_folders(data_dir / "clips")
    fit_dir = tmp_path / "fits"
    for folder in folders:
        truth = json.loads((folder / "ground_truth.json").read_text())
        frames = [{"frame": t, "bone_rotations_euler_xyz": r} for t, r in enumerate(truth["bone_rotations_euler_xyz"])]
        (fit_dir / folder.name).mkdir(parents=True)
        (fit_dir / folder.name / "poses.json").write_text(json.dumps({"frames": frames}))
    task = s2.Stage2Task(small_stage2(stage1_run, "teacher=fit", f"data.fit_dir={fit_dir}"))
    task.run_dir = tmp_path / "run"
    train_set, _ = task.build_datasets(data_dir)
    truth = json.loads((folders[0] / "ground_truth.json").read_text())["bone_rotations_euler_xyz"]
    assert torch.allclose(train_set.records[0]["teacher"], torch.tensor(truth, dtype=torch.float32))


# --------------------------------------------------------------------------- generation and evaluation


@pytest.fixture(scope="module")
def stage2_run(stage1_run, data_dir, tmp_path_factory):
    run = tmp_path_factory.mktemp("stage2") / "run"
    train(small_stage2(stage1_run, "teacher=network", "trainer.steps=3"), data_dir, run, show_progress=False)
    return run


class _Done:
    def __init__(self, returncode, stdout, stderr):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def run_cli(*args):
    """`ponymitsuba ARGS` in this process (the train test above runs the real command line once)."""
    import contextlib
    import io

    from ponymitsuba.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return _Done(code, out.getvalue(), err.getvalue())


def test_generate_writes_chained_motions_meshes_and_videos(stage2_run, tmp_path):
    out = tmp_path / "gen"
    done = run_cli("generate", "--run", stage2_run, "--out", out, "--motions", "2", "--frames", "11", "--resolution", "48", "--spp", "1", "--quiet")
    assert done.returncode == 0, done.stderr[-3000:]
    doc = json.loads((out / "motions.json").read_text())
    assert doc["schema"] == "ponymitsuba motions v1" and doc["frames_per_sequence"] == FRAMES and len(doc["motions"]) == 2
    for motion in doc["motions"]:
        frames = motion["frames"]
        assert len(frames) == 11 and len(frames[0]["bone_rotations"]) == 20 and len(frames[0]["joints"]) == 21
        # K=4: sample (4) + transition (2) + sample (4) + transition (2) ... cut to 11; seams where segments meet
        assert motion["seams"] == [4, 6, 10]
        assert len(list((out / "meshes" / motion["name"]).glob("*.ply"))) == 11 and (out / motion["video"]).stat().st_size > 0
    from ponymitsuba.train.generate import read_motions

    motions = read_motions(out / "motions.json")
    assert motions[0]["angles"].shape == (11, 20, 3)


def test_chained_seams_are_no_larger_than_the_steps_inside(stage2_run):
    from ponymitsuba.train.generate import chain, load_motion_run, seam_report

    model = load_motion_run(stage2_run).model
    motion = chain(model, 50, torch.Generator().manual_seed(3))
    assert motion["angles"].shape == (50, 20, 3)
    # the first frame of each transition equals the sequence before it after the residual spreading, and so on
    sequences = [s for s in motion["segments"] if s["kind"] == "sample"]
    assert len(sequences) * FRAMES + (len(sequences) - 1) * (FRAMES - 2) >= 50
    report = seam_report(motion["angles"], motion["seams"])
    assert report["seams"] == len(motion["seams"]) > 0
    assert report["max_seam_step_deg"] <= report["max_inside_step_deg"] * 1.5 + 1e-3


def test_generate_bad_inputs_stop_and_leave_nothing_half_written(stage1_run, stage2_run, data_dir, tmp_path):
    from PIL import Image

    from ponymitsuba.train.generate import read_motions

    done = run_cli("generate", "--run", stage1_run, "--out", tmp_path / "a", "--quiet")
    assert done.returncode == 2 and "generation needs a stage-2" in done.stderr and not (tmp_path / "a").exists()
    image = tmp_path / "cat.png"
    Image.new("RGB", (32, 32), (120, 90, 60)).save(image)
    done = run_cli("generate", "--run", stage2_run, "--out", tmp_path / "b", "--image", image, "--quiet")
    assert done.returncode == 2 and "no animal mask for the image" in done.stderr and not (tmp_path / "b").exists()
    Image.new("L", (32, 32), 0).save(tmp_path / "cat_mask.png")
    done = run_cli("generate", "--run", stage2_run, "--out", tmp_path / "c", "--image", image, "--quiet")
    assert done.returncode == 2 and "the mask is empty" in done.stderr and not (tmp_path / "c").exists()
    bad = tmp_path / "motions.json"
    bad.write_text(json.dumps({"motions": [{"frames": [{"bone_rotations": [[0.0, float("nan"), 0.0]] + [[0.0] * 3] * 19}]}]}))
    with pytest.raises(InputError, match="motion 0 frame 0: bone_rotations holds NaN"):
        read_motions(bad)
    empty = tmp_path / "empty_run"
    empty.mkdir()
    (empty / "config.json").write_text((stage2_run / "config.json").read_text())
    done = run_cli("generate", "--run", empty, "--out", tmp_path / "d", "--quiet")
    assert done.returncode == 2 and "no checkpoint" in done.stderr


def test_generate_from_a_clip_frame_takes_its_viewpoint(stage2_run, data_dir, tmp_path):
    from ponymitsuba.data.clips import sequence_folders
    from ponymitsuba.train.generate import generate

    clip = sequence_folders(data_dir / "clips")[0]
    path = generate(stage2_run, tmp_path / "gen", clip=clip, frame=1, motions=1, resolution=32, spp=1, show_progress=False)
    doc = json.loads(path.read_text())
    assert doc["subject"]["kind"] == "clip" and doc["subject"]["source"].endswith("#1")
    assert len(doc["motions"][0]["frames"]) == FRAMES
    translation = doc["motions"][0]["frames"][0]["root"]["translation"]
    assert translation[2] > 1.0  # the reconstructed animal stands in front of the crop camera, not at the origin


def test_evaluate_reports_reconstruction_generation_baselines_and_the_chain(stage2_run, data_dir):
    done = run_cli("evaluate", "--run", stage2_run, "--data", data_dir, "--samples", "4", "--json", "--quiet")
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["reconstruction"]["clips"] == 1 and 0.0 <= report["reconstruction"]["pck"] <= 1.0
    table = report["generation"]
    assert {"generated", "rest", "random", "teacher_train", "heldout_truth", "train_truth"} <= set(table)
    assert table["rest"]["diversity"] == 0.0 and table["rest"]["strength"] == 0.0 and table["rest"]["foot_skating"] == 0.0
    assert table["random"]["strength"] > table["heldout_truth"]["strength"]  # independent random frames jump about
    assert report["chain"]["frames"] == 50
    assert json.loads((stage2_run / "evaluation.json").read_text())["generation"]["generated"]["mcd"] == table["generated"]["mcd"]


@pytest.mark.slow  # about 3 minutes: 9 small runs and a rendered set of 50-frame clips
def test_ablate_trains_every_row_writes_the_tables_and_resumes_without_training(stage1_run, data_dir, tmp_path, monkeypatch):
    from ponymitsuba.train import ablate, trainer

    preset = ablate.AblationPreset(steps=2, render_steps=1, samples=2, long_clips=2, long_frames=50, long_heldout=1, long_resolution=48,
                                   overrides=(f"model.frames={FRAMES}", "data.heldout_clips=1", "model.width=16", "model.layers=1",
                                              "model.feedforward=32", "trainer.batch_clips=2", "teacher=network", "trainer.eval_every=0"))
    report = ablate.run_ablation(stage1_run, data_dir, tmp_path / "abl", preset, show_progress=False)
    tables = report["tables"]
    assert set(tables["table1"]) == {"final", "no_spatial", "no_teacher", "no_vae"}
    assert all(0.0 <= r["mask_iou"] <= 1.0 for r in tables["table1"].values())
    assert all(tables["table2"][k]["mcd"] is not None for k in ("10", "20", "50"))
    assert tables["table3"]["0.001"]["mask_iou"] == tables["table1"]["final"]["mask_iou"]
    text = (tmp_path / "abl" / "ablation.md").read_text()
    assert "Table 1" in text and "| no_vae |" in text and "| 50 |" in text and "44.3%" in text
    monkeypatch.setattr(trainer, "train", lambda *a, **k: pytest.fail("a finished row was trained again"))
    again = ablate.run_ablation(stage1_run, data_dir, tmp_path / "abl", preset, show_progress=False)
    assert again["tables"] == tables
