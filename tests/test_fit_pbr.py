"""`fit` through the physically based "pbr" mode (`FitConfig.shading`): the light and the principled
roughness are fitted; the default ("shading") is covered by tests/test_fit.py."""

import json
import math

import pytest
import torch

from ponymitsuba.config import apply_overrides
from ponymitsuba.errors import InputError
from ponymitsuba.train.fit import ClipModel, FitConfig, FitContext, Targets, clip_loss, fit_clip

# The demo test's tiny schedule (tests/test_demo.py TINY.fit_set): 2 steps a stage, no searches.
TINY = ("hypotheses=2", "hypothesis_steps=2", "candidates=1", "candidate_steps=2", "coarse_steps=2", "coarse_candidates=1",
        "fine_steps=2", "library_motions=1", "restarts=1", "pose_library=false", "leg_swaps=false", "bone_search=false",
        "tail_root_search=false", "propagate_reach=0", "refine_rig=false", "finish_finalists=false", "fit_faces=800")


def test_shading_is_validated_and_defaults_to_the_lambertian_mode():
    cfg = FitConfig()
    assert cfg.shading == "shading" and not cfg.fits_roughness
    with pytest.raises(InputError, match="shading"):
        FitConfig(shading="phong").validate()
    with pytest.raises(InputError, match="bsdf"):
        apply_overrides(FitConfig(), ["shading=pbr", "pbr.bsdf=glass"]).validate()
    cfg = apply_overrides(FitConfig(), ["shading=pbr", "pbr.bsdf=principled", "pbr.roughness=0.3"])
    cfg.validate()
    assert cfg.fits_roughness and cfg.pbr.roughness == 0.3


def test_the_light_and_the_roughness_get_gradients_through_pbr():
    from ponymitsuba.instance import builtin_instance
    from ponymitsuba.scenes.camera import Camera

    resolution, frames = 32, 2
    cfg = apply_overrides(FitConfig(resolution=resolution, coarse_resolution=resolution), ["shading=pbr", "pbr.bsdf=principled"])
    cfg.validate()
    instance = builtin_instance(0, skinning="public")
    ctx = FitContext(cfg, instance, 25.0, world_to_camera=Camera(width=resolution, height=resolution).world_to_camera)
    model = ClipModel(instance, frames, refine=False, proportions=False, max_angle_deg=cfg.max_angle_deg, roughness=cfg.pbr.roughness)
    with torch.no_grad():
        model.root_rotation[:, 1] = math.pi / 2
    masks = torch.zeros(frames, resolution, resolution)
    masks[:, 8:24, 6:26] = 1.0
    targets = Targets(masks, torch.zeros(frames, 2, resolution, resolution), torch.full((frames, resolution, resolution, 3), 0.6), resolution)
    loss, image = clip_loss(ctx, model, targets, articulate=True, shade=True, seed=3)
    loss.backward()
    assert image.shape == (frames, resolution, resolution, 4) and image[..., 3].sum() > 0
    for name in ("light_direction", "light_raw", "albedo_raw", "roughness_raw"):
        grad = getattr(model, name).grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0, name


@pytest.mark.slow  # 45 s on a quiet 2-core machine; the gradient test above keeps pbr fitting in the default run
def test_a_tiny_fit_through_pbr_runs_to_the_end(tmp_path):
    from ponymitsuba.dataset.video import VideoConfig, run_video

    run_video(VideoConfig(gait="walk", frames=2, resolution=48, spp=2, seed=2), tmp_path / "clip")
    mesh = json.loads((tmp_path / "clip" / "ground_truth.json").read_text())["source"]["mesh"]
    cfg = apply_overrides(FitConfig(resolution=32, coarse_resolution=16, frames=2), [*TINY, "shading=pbr", "pbr.bsdf=principled"])
    metrics = fit_clip(tmp_path / "clip", mesh, tmp_path / "out", cfg, show_progress=False)
    assert metrics["frames"] == 2 and 0.0 <= metrics["mask_iou"] <= 1.0
    written = json.loads((tmp_path / "out" / "poses.json").read_text())
    assert written["config"]["shading"] == "pbr" and written["config"]["pbr"]["bsdf"] == "principled"
    assert 0.0 < written["clip"]["roughness"] < 1.0
