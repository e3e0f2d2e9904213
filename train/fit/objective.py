"""The fit's objective: renders of the clip model and their losses (SPEC section 5, through
`ponymitsuba.losses`): mask L2, the two-sided distance transform, the RGB term on the solid
overlap, temporal smoothness of the root pose and the articulation, the camera floor (a camera
below the animal priced) and the regularisers."""

from __future__ import annotations

import math

import torch

from ponymitsuba import losses
from ponymitsuba.train.fit.config import FitConfig
from ponymitsuba.train.fit.context import FitContext, Targets
from ponymitsuba.train.fit.model import ClipModel, camera_elevation_sine


def render_clip(ctx: FitContext, model: ClipModel, vertices: torch.Tensor, resolution: int, shade: bool, seed: int, spp: int = 4,
                faces: torch.Tensor | None = None) -> torch.Tensor:
    """Renders [N, R, R, 4] (colour premultiplied, alpha) of posed vertices [N, V, 3] in the crop camera,
    with the model's light and albedo (mode `cfg.shading`: "shading" or "pbr", the latter with the
    model's material) or the mask alone; `faces` [F, 3] index `vertices` (default: the fit mesh's)."""
    from ponymitsuba.render import RenderSettings, render

    cfg = ctx.cfg
    faces = ctx.faces if faces is None else faces
    mode = cfg.shading if shade else "mask"
    if mode == "pbr":
        settings = RenderSettings(mode=mode, width=resolution, height=resolution, fov_deg=ctx.fov, seed=seed, spp=spp, pbr=cfg.pbr)
        return render(vertices, faces, ctx.w2c.expand(vertices.shape[0], 4, 4), lights=model.lights(), albedo=model.albedo(),
                      settings=settings, material=model.material())
    settings = RenderSettings(mode=mode, width=resolution, height=resolution, fov_deg=ctx.fov, seed=seed, spp=spp)
    return render(vertices, faces, ctx.w2c.expand(vertices.shape[0], 4, 4), lights=model.lights(), albedo=model.albedo(), settings=settings)


def colour_distance(image: torch.Tensor, targets: Targets, settings) -> torch.Tensor:
    """[T] `losses.image_loss` (`settings`: a `losses.ImageLossSettings`) of renders [T, R, R, 4] against the
    targets' colours, only where both the render and the target are solid (`losses.solid_overlap`)."""
    predicted = image[..., 3]
    overlap = losses.solid_overlap(predicted, targets.masks)
    return losses.image_loss(image[..., :3].permute(0, 3, 1, 2), targets.images.permute(0, 3, 1, 2), predicted, targets.masks, settings, weight=overlap)


def image_terms(image: torch.Tensor, targets: Targets, cfg: FitConfig, shade: bool, rgb_weight: float | None = None) -> tuple[torch.Tensor, dict]:
    """Per-frame image loss [T] of renders [T, R, R, 4] (mask, two-sided DT, RGB with `rgb_weight`,
    default `cfg.rgb_weight`), and its terms."""
    predicted = image[..., 3]  # [T, R, R]
    terms = {
        "mask": losses.mask_l2(predicted, targets.masks),
        "dt": losses.mask_two_sided_dt(predicted, targets.dts[:, 0], targets.dts[:, 1]),
    }
    per_frame = cfg.mask_weight * terms["mask"] + cfg.dt_weight * terms["dt"]
    if shade:
        terms["rgb"] = colour_distance(image, targets, cfg.image_loss_settings())
        per_frame = per_frame + (cfg.rgb_weight if rgb_weight is None else rgb_weight) * terms["rgb"]
    return per_frame, terms


def tip_term(ctx: FitContext, vertices: torch.Tensor, targets: Targets) -> torch.Tensor:
    """[N] `losses.tip_matching` of the fit mesh's end points (`context.TIP_LANDMARKS`) in posed vertices
    [N, V, 3] against the tips of the targets' silhouettes (N frames of `targets`)."""
    from ponymitsuba.render.reference import project

    points = vertices[:, ctx.end_vertices]  # [N, 6, 3]
    size = targets.resolution
    uv = project(points, ctx.w2c.expand(len(points), 4, 4), ctx.fov, size, size)[..., :2]
    return losses.tip_matching(uv, targets.frame_tips(), size)


def camera_floor_term(ctx: FitContext, model: ClipModel) -> torch.Tensor:
    """[T] the squared shortfall (radians) of the camera's elevation over the posed animal under
    `FitConfig.camera_floor_deg` (0 where the camera is at or above it)."""
    elevation = torch.asin(camera_elevation_sine(model.root_rotation, ctx.world_to_camera).clamp(-1.0 + 1e-6, 1.0 - 1e-6))
    return torch.relu(math.radians(ctx.cfg.camera_floor_deg) - elevation) ** 2


def clip_loss(ctx: FitContext, model: ClipModel, targets: Targets, articulate: bool, shade: bool, seed: int,
              rgb_weight: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The loss of the whole clip (image terms, smoothness, regularisers of the stages that move
    the articulation) by one render with `seed`, and that render [T, R, R, 4] (detached); the RGB
    term weighted by `rgb_weight` (default `FitConfig.rgb_weight`)."""
    cfg = ctx.cfg
    vertices = model.vertices(ctx.rest)
    frames = vertices.shape[0]
    image = render_clip(ctx, model, vertices, targets.resolution, shade, seed)
    per_frame, terms = image_terms(image, targets, cfg, shade, rgb_weight)
    if cfg.tip_weight > 0:
        terms["tips"] = tip_term(ctx, vertices, targets)
        per_frame = per_frame + cfg.tip_weight * terms["tips"]
    if cfg.camera_floor_weight > 0:
        terms["camera_floor"] = camera_floor_term(ctx, model)
        per_frame = per_frame + cfg.camera_floor_weight * terms["camera_floor"]
    loss = per_frame.mean()
    if frames > 1:
        loss = loss + cfg.smooth_weight * ((model.root_rotation[1:] - model.root_rotation[:-1]) ** 2).mean()
        loss = loss + cfg.smooth_weight * ((model.root_translation[1:] - model.root_translation[:-1]) ** 2).mean()
    if articulate:
        rotations = model.rotations()
        bend = model.tail_bend_angles()
        if bend is not None:  # the tail strand's second joint: two more angles of the pose, held like a bone's
            rotations = torch.cat([rotations.flatten(1), bend], 1)  # [T, 20 * 3 + 2]
        if frames > 2:
            loss = loss + cfg.smooth_weight * losses.articulation_smoothness(rotations, dim=0)
        loss = loss + cfg.articulation_weight * losses.articulation_regulariser(rotations) + cfg.rig_weight * model.rig.regulariser()
    if not torch.isfinite(loss):
        raise FloatingPointError(f"the fitting loss became NaN or Inf ({ {k: v.tolist() for k, v in terms.items()} })")
    return loss, image.detach()


@torch.no_grad()
def score(ctx: FitContext, model: ClipModel, seed: int) -> float:
    """The loss of `model` at the fine size, by one render with `seed` (models compared by the
    same seed see the same samples), the RGB term weighted as the discrete choices weight it
    (`FitConfig.choice_rgb_weight`)."""
    return float(clip_loss(ctx, model, ctx.fine, True, ctx.shade, seed, ctx.cfg.choice_rgb_weight)[0])


@torch.no_grad()
def rgb_distance(ctx: FitContext, model: ClipModel, seed: int, spp: int = 8) -> float:
    """The RGB loss of `model` (unweighted, the mean over the frames) against the fine targets, by one render with `seed`."""
    vertices = model.vertices(ctx.rest)
    image = render_clip(ctx, model, vertices, ctx.fine.resolution, True, seed, spp=spp)
    return float(colour_distance(image, ctx.fine, ctx.cfg.image_loss_settings()).mean())


def frame_costs(ctx: FitContext, model: ClipModel, targets: Targets, seed: int, candidates: torch.Tensor, chunk: int = 8, spp: int = 4) -> torch.Tensor:
    """Image loss [C, T] (with the tip term, `FitConfig.tip_weight`, and the RGB term weighted by
    `FitConfig.choice_rgb_weight`) of every frame of the clip posed with each raw articulation of
    `candidates` [C, T, 20, 3], rendered on the search mesh (`FitConfig.search_faces`) where there is one."""
    frames = candidates.shape[1]
    weights = model.weights(ctx.rest)
    if ctx.cfg.tip_weight > 0:
        targets.frame_tips()  # found once on the clip's frames, then repeated with them
    costs = []
    for start in range(0, len(candidates), chunk):
        raw = candidates[start : start + chunk]
        vertices = torch.cat([model.vertices(ctx.rest, weights=weights, rotations=model.to_angles(r)) for r in raw])
        repeated = targets.repeat(len(raw))
        tips = ctx.cfg.tip_weight * tip_term(ctx, vertices, repeated) if ctx.cfg.tip_weight > 0 else 0.0
        if ctx.search_vertices is not None:
            vertices = vertices[:, ctx.search_vertices]
        image = render_clip(ctx, model, vertices, targets.resolution, ctx.shade, seed, spp=spp, faces=ctx.search_faces)
        costs.append((image_terms(image, repeated, ctx.cfg, ctx.shade, ctx.cfg.choice_rgb_weight)[0] + tips).reshape(len(raw), frames))
    return torch.cat(costs)
