"""Stage 1 through Mitsuba: data split, gradients into the encoder, reproducible steps, evaluation, presets."""

import dataclasses

import pytest
import torch

from ponymitsuba import losses as L
from ponymitsuba.errors import InputError
from ponymitsuba.train.stage1 import Stage1Config, Stage1Task, quick_preset
from ponymitsuba.train.task import StepOutput, preset, preset_names, task_for

RES = 64
FRAMES = 4


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """A tiny `render dataset` folder: 3 clips x 4 frames at 64 px."""
    from ponymitsuba.dataset.video import DatasetConfig, run_dataset

    out = tmp_path_factory.mktemp("stage1_data")
    run_dataset(DatasetConfig(clips=3, frames=FRAMES, resolution=RES, spp=2, seed=5), out, show_progress=False)
    return out


def small_config(**losses) -> Stage1Config:
    cfg = quick_preset()
    cfg.data.resolution, cfg.data.clip_length, cfg.data.heldout_clips = RES, FRAMES, 1
    enc = cfg.model.encoder
    enc.conv_channels, enc.feature_dim, enc.global_dim = [8, 8, 16, 16], 8, 16
    cfg.model.articulation.hidden, cfg.model.articulation.pe_dim = 16, 8
    cfg.model.deformation.hidden, cfg.model.viewpoint.hidden = 16, 16
    cfg.render.spp, cfg.render.spp_grad, cfg.render.silhouette_samples = 2, 2, 1024
    cfg.torch_threads = None  # leave the test process' thread count alone
    cfg.refine.steps = 0  # the network's own prediction (tests/test_refine.py covers the refinement)
    for name, value in losses.items():
        setattr(cfg.losses, name, value)
    return cfg


@pytest.fixture(scope="module")
def task():
    return Stage1Task(small_config())


def batch_of(item) -> dict:
    return {k: (v[None] if isinstance(v, torch.Tensor) and v.dim() > 0 else v) for k, v in item.items()}


def test_presets_are_registered():
    assert {"quick", "full"} <= set(preset_names())
    quick, full = preset("quick"), preset("full")
    assert isinstance(quick, Stage1Config) and quick.stage == "stage1"
    assert quick.data.resolution == 128 and quick.data.clip_length == 10
    assert quick.hypotheses.render_clips == 1  # Mitsuba renders 1 clip x 10 frames per step; the other clips train through the proxy
    assert quick.model.encoder.kind == "conv"
    assert quick.refine.steps > 0 and quick.refine.scale and full.refine.steps == 0  # the public code has no refinement
    assert full.data.resolution == 256 and full.model.encoder.kind == "dino_vit" and full.model.encoder.patch_size == 8
    assert isinstance(task_for(quick), Stage1Task)
    assert dataclasses.asdict(quick)["losses"]["mask_inv_dt"] == 100.0  # plain data, JSON-able


def test_bad_options_are_refused():
    cfg = small_config()
    cfg.hypotheses.mode = "best"
    with pytest.raises(InputError, match="hypotheses.mode"):
        Stage1Task(cfg)
    cfg = small_config()
    cfg.hypotheses.mode = "sample"  # renders every clip: render_clips does not apply
    with pytest.raises(InputError, match="render_clips"):
        Stage1Task(cfg)


def test_proxy_mode_renders_only_the_first_clip(data_dir):
    from ponymitsuba.train.trainer import collate_items

    task = Stage1Task(small_config())
    torch.manual_seed(0)
    model = task.build_model()
    train, _ = task.build_datasets(data_dir)
    shapes = []
    original = task._render
    task._render = lambda vertices, *rest: shapes.append(tuple(vertices.shape)) or original(vertices, *rest)
    out = task.step(model, collate_items([train[0], train[1]]), step=0, render_seed=1, want_images=False)
    out.loss.backward()
    assert shapes == [(FRAMES, model.rest_vertices.shape[0], 3)]  # one clip through Mitsuba
    assert 0.0 <= out.scalars["hypothesis_agreement"] <= 1.0 and out.scalars["proxy_chosen"] <= out.scalars["proxy_mean"] + 1e-9


def test_datasets_hold_out_the_last_clips(task, data_dir):
    train, heldout = task.build_datasets(data_dir)
    assert len(train) == 2 and len(heldout) == 1
    assert heldout.folders[0].name == "00002"
    item = train[0]
    assert item["images"].shape == (FRAMES, 3, RES, RES) and item["dts_inside"].shape == (FRAMES, 1, RES, RES)
    inside = item["masks"] > 0.5
    assert (item["dts_inside"][inside] > 0).all() and (item["dts_inside"][~inside] == 0).all()
    assert torch.allclose(item["dts_inside"], L.interior_distance_transform(item["masks"]))
    with pytest.raises(InputError, match="no training clips"):
        Stage1Task(dataclasses.replace(small_config(), data=dataclasses.replace(small_config().data, heldout_clips=3))).build_datasets(data_dir)


def test_mask_gradient_reaches_the_encoder(data_dir):
    # only the rendered-mask loss: any encoder gradient came through Mitsuba's silhouette derivative
    cfg = small_config(mask_inv_dt=0.0, rgb=0.0, articulation_smooth=0.0, articulation_reg=0.0, deformation_reg=0.0, hypothesis_score=0.0, proxy=0.0)
    cfg.render.mode = "mask"
    task = Stage1Task(cfg)
    torch.manual_seed(0)
    model = task.build_model()
    train, _ = task.build_datasets(data_dir)
    out = task.step(model, batch_of(train[0]), step=0, render_seed=3, want_images=False)
    assert isinstance(out, StepOutput) and out.loss.dim() == 0
    out.loss.backward()
    first_conv = model.encoder.stages[0][0].weight.grad
    assert first_conv is not None and torch.isfinite(first_conv).all() and first_conv.abs().sum() > 0
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_step_is_reproducible_with_a_fixed_render_seed(task, data_dir):
    train, _ = task.build_datasets(data_dir)
    batch = batch_of(train[1])

    def run(seed):
        torch.manual_seed(0)
        model = task.build_model()
        out = task.step(model, batch, step=700, render_seed=seed, want_images=False)
        out.loss.backward()
        return out, {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    first, grads_first = run(11)
    second, grads_second = run(11)
    assert first.loss.item() == pytest.approx(second.loss.item(), rel=1e-5)
    assert grads_first.keys() == grads_second.keys()
    for name in grads_first:
        assert torch.allclose(grads_first[name], grads_second[name], rtol=1e-3, atol=1e-7), name
    other, _ = run(12)
    assert other.loss.item() != first.loss.item()  # another seed: other samples, flips, hypotheses


def test_all_hypotheses_mode_and_step_images(data_dir):
    cfg = small_config()
    cfg.hypotheses.mode, cfg.hypotheses.render_clips = "all", None
    task = Stage1Task(cfg)
    torch.manual_seed(1)
    model = task.build_model()
    train, _ = task.build_datasets(data_dir)
    out = task.step(model, batch_of(train[0]), step=0, render_seed=0, want_images=True)
    out.loss.backward()
    picture = out.images["stage1"]
    assert picture.shape == (3, 3 * RES, FRAMES * RES) and picture.min() >= 0 and picture.max() <= 1
    assert 0.0 <= out.scalars["mask_iou"] <= 1.0 and "loss_rgb" in out.scalars


class _FixedModel(torch.nn.Module):
    """Two hypotheses per frame: 0 far off-screen, 1 the rest animal in front of the camera; 1 predicts the lower loss."""

    def __init__(self, reference):
        super().__init__()
        self.register_buffer("faces", reference.faces)
        self.register_buffer("world_to_camera", reference.world_to_camera)
        self.visible = reference.rest_vertices + torch.tensor([0.0, 0.0, 10.0 - reference.viewpoint.nominal_depth])
        self.hidden = reference.rest_vertices + torch.tensor([50.0, 0.0, 0.0])

    def forward(self, images, masks=None):
        frames = images.shape[0] * images.shape[1]
        return {"predicted_loss": torch.tensor([5.0, 1.0]).expand(frames, 2)}

    def posed_vertices(self, out, chosen=None, vertex_index=None):
        vertices = torch.stack([self.hidden, self.visible]).expand(chosen.shape[0], 2, -1, -1)
        return vertices.gather(1, chosen[:, :, None, None].expand(-1, -1, *vertices.shape[2:]))


def test_evaluate_on_a_hand_made_case(task):
    from ponymitsuba.metrics import mask_iou

    model = _FixedModel(task.build_model())
    images = torch.zeros(1, 3, 3, RES, RES)
    rendered = task.predict_masks(model, images)  # [3, R, R]: the visible animal's soft masks at the eval seed
    assert rendered.shape == (3, RES, RES) and ((rendered >= 0.5).flatten(1).sum(1) > 50).all()
    full = (rendered >= 0.5).float()
    left_half = full[2].clone()
    left_half[:, RES // 2:] = 0.0
    masks = torch.stack([full[0], torch.zeros_like(full[1]), left_half])[:, None]  # exact, empty, half
    expected = (1.0 + 0.0 + float(left_half.sum() / full[2].sum())) / 3.0  # the half is inside the prediction
    assert expected == pytest.approx((1.0 + mask_iou(rendered[2], left_half)) / 3.0)
    result = task.evaluate(model, [{"images": images[0], "masks": masks}])
    assert result["mask_iou"] == pytest.approx(expected)
    assert result["frames"] == 3


def test_quick_preset_trains_two_steps_through_the_cli(data_dir, tmp_path):
    """The full loop (CLI -> trainer -> stage 1 -> Mitsuba -> losses -> Adam -> checkpoint) for 2 steps."""
    import json
    import subprocess
    import sys

    run = tmp_path / "run"
    overrides = [f"data.resolution={RES}", f"data.clip_length={FRAMES}", "data.heldout_clips=1", "trainer.steps=2",
                 "trainer.batch_clips=1", "trainer.checkpoint_every=1", "trainer.image_every=1", "trainer.log_every=1"]
    cmd = [sys.executable, "-m", "ponymitsuba", "train", "--config", "quick", "--data", str(data_dir), "--out", str(run), "--quiet"]
    for item in overrides:
        cmd += ["--set", item]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    losses = [json.loads(line) for line in (run / "losses.jsonl").read_text().splitlines()]
    assert [entry["step"] for entry in losses] == [0, 1] and all(torch.isfinite(torch.tensor(e["loss"])) for e in losses)
    checkpoint = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert checkpoint["step"] == 2
    assert json.loads((run / "config.json").read_text())["stage"] == "stage1"
    assert any((run / "tensorboard").iterdir())


def test_stopped_and_resumed_stage1_run_repeats_the_loss_curve(data_dir, tmp_path):
    """2 steps, stop, resume to 4: the same losses as 4 uninterrupted steps (render seeds, RNG and data order restored)."""
    import json

    from ponymitsuba.train.trainer import train

    def run(folder, steps, resume=False):
        cfg = small_config()
        cfg.trainer.steps, cfg.trainer.batch_clips, cfg.trainer.checkpoint_every = steps, 1, 2
        cfg.trainer.image_every, cfg.trainer.eval_every = 0, 0
        train(cfg, data_dir, folder, resume=resume, show_progress=False)
        return [json.loads(line)["loss"] for line in (folder / "losses.jsonl").read_text().splitlines()]

    straight = run(tmp_path / "straight", 4)
    run(tmp_path / "stopped", 2)
    resumed = run(tmp_path / "stopped", 4, resume=True)
    assert len(straight) == len(resumed) == 4
    assert resumed == pytest.approx(straight, rel=1e-5, abs=1e-7)


def test_quick_preset_under_torchrun_two_ranks_agree(data_dir, tmp_path):
    """Stage 1 (Mitsuba in each process) under `torchrun --nproc_per_node 2` with gloo: 2 steps, and
    both ranks hold the same weights afterwards (checksums written by each rank)."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    run = tmp_path / "ddp"
    bin_dir = Path(sys.executable).parent
    overrides = [f"data.resolution={RES}", f"data.clip_length={FRAMES}", "data.heldout_clips=1", "trainer.steps=2",
                 "trainer.batch_clips=1", "trainer.checkpoint_every=1", "trainer.eval_every=0"]
    cmd = [str(bin_dir / "torchrun"), "--standalone", "--nproc_per_node", "2", str(bin_dir / "ponymitsuba"), "train", "--config", "quick",
           "--data", str(data_dir), "--out", str(run), "--quiet"]
    for item in overrides:
        cmd += ["--set", item]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    ranks = json.loads((run / "ranks.json").read_text())
    assert [r["rank"] for r in ranks] == [0, 1] and ranks[0]["pid"] != ranks[1]["pid"]
    assert ranks[0]["checksum"] == ranks[1]["checksum"]
    assert [json.loads(line)["step"] for line in (run / "losses.jsonl").read_text().splitlines()] == [0, 1]


def test_pbr_mode_trains_the_predicted_light_through_the_rgb_loss(data_dir):
    # render.mode "pbr" (`--set render.mode=pbr`): one step through the physically based mode
    cfg = small_config(mask=0.0, mask_inv_dt=0.0, mask_dt=0.0, articulation_smooth=0.0, articulation_reg=0.0, deformation_reg=0.0, hypothesis_score=0.0, proxy=0.0)
    cfg.render.mode = "pbr"
    cfg.render.pbr = dataclasses.replace(cfg.render.pbr, integrator="direct_projective")
    task = Stage1Task(cfg)
    torch.manual_seed(0)
    model = task.build_model()
    train, _ = task.build_datasets(data_dir)
    out = task.step(model, batch_of(train[0]), step=0, render_seed=3, want_images=False)
    assert out.scalars["loss_rgb"] > 0
    out.loss.backward()
    light = [p.grad for p in model.light.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in light) and sum(float(g.abs().sum()) for g in light) > 0
    cfg.render.mode = "phong"
    with pytest.raises(InputError, match="render.mode"):
        Stage1Task(cfg)
    cfg.render.mode, cfg.render.pbr = "pbr", dataclasses.replace(cfg.render.pbr, bsdf="glass")
    with pytest.raises(InputError, match="bsdf"):
        Stage1Task(cfg)
