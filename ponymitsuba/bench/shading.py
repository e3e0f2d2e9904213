"""`ponymitsuba bench shading`: which image loss recovers a clip best, under each light model.

A clip of the built-in animal (a gallop, known root pose, bone rotations, albedo and light) is
rendered with many samples under each light model ("shading": the Lambertian + ambient model
the training uses; "pbr": Mitsuba's path tracer with shadows, sun and uniform sky, diffuse
BSDF; "principled": the same with the principled BSDF, whose roughness is fitted too; "envmap": the diffuse path tracer lit by an environment map alone, a
sky with a sun lobe, whose rotation is the fitted light). For
each (light model x image loss x colour space), `starts` perturbed copies of the truth are
fitted back with Adam through `losses.image_loss` alone (region "full" by default: the
composited colour carries the silhouette's gradient too, also in "pbr" whose alpha has none),
and:

* errors against the truth at the end: posed vertices (mean distance, mesh units; the animal is
  about 2 long), root rotation (deg), bone rotations (mean |Euler difference|, deg), albedo
  (mean |linear difference|), light direction (deg; "envmap": the map's rotation), roughness ("principled");
* steps and seconds to converge: the first step at which the mean over the fitted groups of
  (error / error at the start) falls to `converge_fraction` (None: not within the steps);
* gradient noise at the first start: sqrt(sum of the per-parameter variances over `seeds`
  render seeds) / |mean gradient|, the gradient over every fitted parameter;
* gradient bias: |mean gradient over the seeds - high-sample reference gradient| / |reference|
  (the reference: `ref_spp` samples per pixel and 16x the silhouette samples; with few seeds
  the mean's own noise, about noise / sqrt(seeds), is part of this figure).

Written under --out: shading_bench.json, shading_bench.md and plots (convergence.png,
final_errors.png, noise_bias.png).

    ponymitsuba bench shading --out out/bench-shading
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ponymitsuba.errors import InputError

LIGHT_MODELS = ("shading", "pbr", "principled", "envmap")


@dataclass
class ShadingBenchConfig:
    """Size of the shading benchmark (the defaults are sized for under 30 minutes on 2 cores; docs/experiments has the run)."""

    models: tuple[str, ...] = ("shading", "pbr")
    """Light models the clip is rendered and fitted with: "shading" (Lambertian + ambient), "pbr" (path traced,
    diffuse BSDF, sun and uniform sky), "principled" (the same with the principled BSDF: its roughness is fitted too)
    and / or "envmap" (path traced, diffuse BSDF, lit by an environment map alone, a sky with a bright sun lobe:
    its rotation about the vertical is the fitted light)."""
    kinds: tuple[str, ...] = ("l1", "l2", "charbonnier", "ssim", "ms_ssim", "gradient")
    """Image losses (`losses.ImageLossSettings.kind`)."""
    spaces: tuple[str, ...] = ("linear", "srgb")
    """Colour spaces of the losses."""
    region: str = "full"
    """Pixels of the loss ("full" or "mask", `losses.ImageLossSettings.region`)."""
    frames: int = 1
    """Frames of the clip (gallop phases evenly spaced over its cycle). One by default, so that three starts per row fit
    the 30-minute budget: a pbr frame costs the same alone as in a batch."""
    resolution: int = 64
    """Image side in pixels."""
    steps: int = 30
    """Adam steps of each fit."""
    starts: int = 3
    """Perturbed starts fitted per combination (errors and times are their means; each frame of a start has its own
    perturbation; start k is the same perturbation and render seeds in every row, so rows are paired). Their spread is the
    benchmark's run-to-run noise (`vertex_std`), and two rows differ beyond it when their paired difference exceeds twice
    its standard error (the "Differences" table). At least 2 for a noise figure."""
    seeds: int = 4
    """Render seeds of the gradient noise and bias estimate."""
    spp: int = 4
    """Samples per pixel of the fits (primal and gradient)."""
    target_spp: int = 64
    """Samples per pixel of the ground-truth images."""
    ref_spp: int = 64
    """Samples per pixel of the reference gradient (bias)."""
    root_deg: float = 8.0
    """Perturbation of the root rotation: this angle about a random axis, per frame."""
    translation: float = 0.05
    """Standard deviation of the root translation's perturbation (mesh units)."""
    bone_deg: float = 8.0
    """Standard deviation of the bone Euler angles' perturbation (degrees)."""
    albedo_logit: float = 0.5
    """Standard deviation of the albedo's perturbation in logit space."""
    light_deg: float = 20.0
    """Perturbation of the light direction (degrees about a random axis)."""
    roughness: float = 0.4
    """True roughness of the "principled" model."""
    roughness_logit: float = 1.0
    """Standard deviation of the roughness's perturbation in logit space ("principled")."""
    lr: float = 0.02
    """Adam learning rate (radians, mesh units, logits)."""
    converge_fraction: float = 0.4
    """Converged: the mean relative error of the fitted groups at or below this."""
    seed: int = 0
    """Seed of the perturbations and the render seeds."""

    def validate(self) -> None:
        from ponymitsuba.losses import IMAGE_LOSS_KINDS, IMAGE_LOSS_REGIONS, IMAGE_LOSS_SPACES

        for name, values, allowed in (("models", self.models, LIGHT_MODELS), ("kinds", self.kinds, IMAGE_LOSS_KINDS),
                                      ("spaces", self.spaces, IMAGE_LOSS_SPACES), ("region", (self.region,), IMAGE_LOSS_REGIONS)):
            unknown = [v for v in values if v not in allowed]
            if unknown or not values:
                raise InputError(f"bench shading: {name} {list(values)}: unknown {unknown}; one of {', '.join(allowed)}")
        for name in ("frames", "resolution", "starts", "seeds", "spp", "target_spp", "ref_spp"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"bench shading: {name} must be >= 1, got {getattr(self, name)}")
        if int(self.steps) < 0:
            raise InputError(f"bench shading: steps must be >= 0, got {self.steps}")


# --------------------------------------------------------------------------- the clip


@dataclass
class _Truth:
    rotations: torch.Tensor  # [F, 20, 3] bone Euler angles
    root_rotation: torch.Tensor  # [F, 3] axis-angle
    root_translation: torch.Tensor  # [F, 3]
    albedo: torch.Tensor  # [3] linear
    light: torch.Tensor  # [3] unit, towards the light (world)
    env_rotation: float = 0.6  # radians about world +y ("envmap")
    roughness: float = 0.4
    ambient: float = 0.3
    diffuse: float = 0.7
    images: dict = field(default_factory=dict)  # model -> [F, R, R, 4] target render

    def light_value(self, model: str) -> torch.Tensor:
        """The light the fit recovers: the direction [3], or under "envmap" the map's rotation (a scalar)."""
        return torch.tensor(self.env_rotation) if model == "envmap" else self.light


ENVMAP_SIZE = (16, 32)
"""Rows x columns of the "envmap" model's lat-long map (row 0 the zenith)."""


def sky_with_sun_lobe(size: tuple[int, int] = ENVMAP_SIZE, sun_elevation_deg: float = 45.0, sun_azimuth_deg: float = 60.0) -> torch.Tensor:
    """Linear RGB texels [H, W, 3] of a lat-long sky: a blue gradient above the horizon, grey ground, and a bright
    sun lobe (exp(20 (cos - 1)), peak 8) that gives the map a direction, so its rotation shows in the shading."""
    height, width = size
    theta = (torch.arange(height, dtype=torch.float64) + 0.5) / height * math.pi  # from the zenith
    phi = (torch.arange(width, dtype=torch.float64) + 0.5) / width * 2.0 * math.pi
    theta, phi = torch.meshgrid(theta, phi, indexing="ij")
    directions = torch.stack([theta.sin() * phi.cos(), theta.cos(), theta.sin() * phi.sin()], dim=-1)  # y up
    elevation, azimuth = math.radians(sun_elevation_deg), math.radians(sun_azimuth_deg)
    sun = torch.tensor([math.cos(elevation) * math.cos(azimuth), math.sin(elevation), math.cos(elevation) * math.sin(azimuth)], dtype=torch.float64)
    up = directions[..., 1:2]
    sky = torch.where(up > 0, torch.tensor([0.20, 0.26, 0.38], dtype=torch.float64) * (1.0 - 0.4 * up), torch.tensor([0.10, 0.09, 0.08], dtype=torch.float64))
    lobe = 8.0 * torch.exp(20.0 * ((directions @ sun)[..., None] - 1.0)) * torch.tensor([1.0, 0.95, 0.85], dtype=torch.float64)
    return (sky + lobe).float()


class _Clip:
    """The built-in animal galloping past the camera, with every quantity of its render known."""

    def __init__(self, cfg: ShadingBenchConfig):
        from ponymitsuba.data.gaits import GaitParams, generate_motion
        from ponymitsuba.instance import builtin_instance
        from ponymitsuba.scenes.camera import Camera

        self.instance = builtin_instance(0, skinning="public")
        frames = int(cfg.frames)
        # a right-lead gallop at evenly spaced phases of its cycle (the gait library's poses)
        rotations = torch.stack([generate_motion(GaitParams(gait="gallop", phase=k / frames, lead="right"), 1, self.instance.skeleton).rotations[0]
                                 for k in range(frames)]).float()
        root = torch.zeros(frames, 3)
        root[:, 1] = torch.linspace(1.3, 1.7, frames)  # about side-on, turning a little
        self.truth = _Truth(rotations=rotations, root_rotation=root, root_translation=torch.zeros(frames, 3),
                            albedo=torch.tensor([0.55, 0.40, 0.28]), light=torch.nn.functional.normalize(torch.tensor([0.4, 0.8, 0.5]), dim=0),
                            roughness=float(cfg.roughness))
        self.faces = torch.as_tensor(self.instance.mesh.faces)
        self.cameras = torch.tensor(Camera.orbit(0.0, 10.0, 6.5).world_to_camera, dtype=torch.float32).expand(frames, 4, 4).contiguous()
        self.frames = frames
        self.env_texels = sky_with_sun_lobe()

    def vertices(self, rotations, root_rotation, root_translation) -> torch.Tensor:
        return self.instance.pose(rotations, root_rotation, root_translation).float()

    def render(self, model: str, resolution: int, spp: int, seed: int, rotations, root_rotation, root_translation, albedo, light,
               roughness=None, silhouette_samples: int = 4096) -> torch.Tensor:
        """[F, R, R, 4] premultiplied linear colour + alpha (light: the direction [3], or the map's rotation under
        "envmap"; roughness: a scalar tensor, "principled" only)."""
        from ponymitsuba.render import Lights, PbrLight, PbrMaterial, RenderSettings, render
        from ponymitsuba.scenes.pbr import PbrOptions

        options = {"principled": PbrOptions(bsdf="principled"), "envmap": PbrOptions(sun=False, envmap_resolution=ENVMAP_SIZE)}.get(model, PbrOptions())
        settings = RenderSettings(width=resolution, height=resolution, mode="shading" if model == "shading" else "pbr", spp=spp, spp_grad=spp,
                                  seed=seed, silhouette_samples=silhouette_samples, pbr=options)
        vertices = self.vertices(rotations, root_rotation, root_translation)
        lights = Lights(direction=light, ambient=torch.tensor(self.truth.ambient), diffuse=torch.tensor(self.truth.diffuse))
        if model == "envmap":
            lights = PbrLight(env_rotation=light, env_texels=self.env_texels)
        material = None
        if model == "principled":
            material = PbrMaterial(roughness=torch.as_tensor(self.truth.roughness if roughness is None else roughness, dtype=torch.float32))
        return render(vertices, self.faces, self.cameras, lights, albedo.expand(vertices.shape[1], 3), settings, material=material)


# --------------------------------------------------------------------------- fitting


def _axis_angle_matrix(v: torch.Tensor) -> torch.Tensor:
    from scipy.spatial.transform import Rotation

    return torch.tensor(Rotation.from_rotvec(v.detach().double().reshape(-1, 3).numpy()).as_matrix()).reshape(*v.shape[:-1], 3, 3)


def _rotation_angle_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    """Mean geodesic angle between the axis-angle rotations a, b [..., 3]."""
    relative = _axis_angle_matrix(a).transpose(-1, -2) @ _axis_angle_matrix(b)
    cos = ((relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    return float(torch.rad2deg(torch.arccos(cos)).mean())


def _random_rotation(count: int, angle_deg: float, generator: torch.Generator) -> torch.Tensor:
    axes = torch.nn.functional.normalize(torch.randn(count, 3, generator=generator), dim=-1)
    return axes * math.radians(angle_deg)


def _compose_axis_angle(delta: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
    from scipy.spatial.transform import Rotation

    out = Rotation.from_rotvec(delta.double().numpy()) * Rotation.from_rotvec(base.double().numpy())
    return torch.tensor(out.as_rotvec(), dtype=torch.float32)


class _Params(torch.nn.Module):
    def __init__(self, truth: _Truth, cfg: ShadingBenchConfig, model: str, generator: torch.Generator):
        super().__init__()
        frames = truth.rotations.shape[0]
        self.root_rotation = torch.nn.Parameter(_compose_axis_angle(_random_rotation(frames, cfg.root_deg, generator), truth.root_rotation))
        self.root_translation = torch.nn.Parameter(truth.root_translation + cfg.translation * torch.randn(frames, 3, generator=generator))
        self.rotations = torch.nn.Parameter(truth.rotations + math.radians(cfg.bone_deg) * torch.randn(truth.rotations.shape, generator=generator))
        albedo_logit = torch.logit(truth.albedo) + cfg.albedo_logit * torch.randn(3, generator=generator)
        self.albedo_raw = torch.nn.Parameter(albedo_logit)
        turn = _random_rotation(1, cfg.light_deg, generator)  # the same draws under every model: starts stay paired
        if model == "envmap":  # the map turned by light_deg, either way
            self.light = torch.nn.Parameter(truth.light_value(model) + math.copysign(math.radians(cfg.light_deg), float(turn[0, 0])))
        else:
            light = _compose_axis_angle(turn, torch.zeros(1, 3))
            self.light = torch.nn.Parameter(_axis_angle_matrix(light)[0].float() @ truth.light)
        self.model = model
        roughness_logit = math.log(truth.roughness / (1.0 - truth.roughness)) + cfg.roughness_logit * float(torch.randn(1, generator=generator))
        self.roughness_raw = torch.nn.Parameter(torch.tensor(roughness_logit), requires_grad=model == "principled")

    def roughness(self) -> torch.Tensor | None:
        return torch.sigmoid(self.roughness_raw) if self.roughness_raw.requires_grad else None

    def albedo(self) -> torch.Tensor:
        return torch.sigmoid(self.albedo_raw)

    def light_value(self) -> torch.Tensor:
        """The light direction (unit), or the map's rotation under "envmap"."""
        return self.light if self.model == "envmap" else torch.nn.functional.normalize(self.light, dim=0)

    def groups(self) -> dict[str, list[torch.nn.Parameter]]:
        groups = {"root": [self.root_rotation, self.root_translation], "bones": [self.rotations], "albedo": [self.albedo_raw],
                  "light": [self.light]}
        if self.roughness_raw.requires_grad:
            groups["roughness"] = [self.roughness_raw]
        return groups

    def errors(self, clip: _Clip) -> dict[str, float]:
        truth = clip.truth
        with torch.no_grad():
            vertices = clip.vertices(self.rotations, self.root_rotation, self.root_translation)
            true_vertices = clip.vertices(truth.rotations, truth.root_rotation, truth.root_translation)
            out = {
                "vertex": float((vertices - true_vertices).norm(dim=-1).mean()),
                "root_deg": _rotation_angle_deg(self.root_rotation, truth.root_rotation),
                "translation": float((self.root_translation - truth.root_translation).norm(dim=-1).mean()),
                "bones_deg": float(torch.rad2deg((self.rotations - truth.rotations).abs()).mean()),
                "albedo": float((self.albedo() - truth.albedo).abs().mean()),
            }
            if self.model == "envmap":
                out["light_deg"] = abs(math.degrees(float(self.light) - truth.env_rotation))
            else:
                out["light_deg"] = float(torch.rad2deg(torch.arccos((self.light_value() @ truth.light).clamp(-1.0, 1.0))))
            if self.roughness_raw.requires_grad:
                out["roughness"] = abs(float(self.roughness()) - truth.roughness)
        return out


def _relative_error(errors: dict, start: dict) -> float:
    ratios = [errors[k] / start[k] for k in ("vertex", "albedo", "light_deg", "roughness") if k in errors and start.get(k, 0.0) > 0]
    return float(sum(ratios) / len(ratios)) if ratios else 0.0


def _loss(clip: _Clip, params: _Params, model: str, settings, spp: int, seed: int, resolution: int, silhouette_samples: int = 4096) -> torch.Tensor:
    from ponymitsuba.losses import image_loss

    image = clip.render(model, resolution, spp, seed, params.rotations, params.root_rotation, params.root_translation, params.albedo(),
                        params.light_value(), params.roughness(), silhouette_samples)
    target = clip.truth.images[model]
    return image_loss(image[..., :3].permute(0, 3, 1, 2), target[..., :3].permute(0, 3, 1, 2), image[..., 3], target[..., 3], settings).mean()


def _gradient(clip, params, model, settings, spp, seed, resolution, silhouette_samples=4096) -> torch.Tensor:
    tensors = [p for group in params.groups().values() for p in group]
    for p in tensors:
        p.grad = None
    _loss(clip, params, model, settings, spp, seed, resolution, silhouette_samples).backward()
    return torch.cat([p.grad.reshape(-1) if p.grad is not None else torch.zeros(p.numel()) for p in tensors]).double()


def _gradient_stats(clip, params, model, settings, cfg: ShadingBenchConfig, base_seed: int) -> dict:
    grads = torch.stack([_gradient(clip, params, model, settings, cfg.spp, base_seed + 7919 * s, cfg.resolution) for s in range(int(cfg.seeds))])
    reference = _gradient(clip, params, model, settings, cfg.ref_spp, base_seed + 104729, cfg.resolution, silhouette_samples=16 * 4096)
    mean = grads.mean(0)
    variance = grads.var(0, unbiased=True) if grads.shape[0] > 1 else torch.zeros_like(mean)
    return {
        "grad_noise": float(variance.sum().sqrt() / mean.norm().clamp_min(1e-30)),
        "grad_bias": float((mean - reference).norm() / reference.norm().clamp_min(1e-30)),
        "grad_cosine": float(torch.nn.functional.cosine_similarity(mean, reference, dim=0)),
    }


def _fit(clip: _Clip, cfg: ShadingBenchConfig, model: str, settings, start: int, seed: int) -> dict:
    generator = torch.Generator().manual_seed(seed)
    params = _Params(clip.truth, cfg, model, generator)
    optimiser = torch.optim.Adam([{"params": group, "lr": cfg.lr} for group in params.groups().values()])
    start_errors = params.errors(clip)
    trace = [_relative_error(start_errors, start_errors)]
    converged_step = converged_seconds = None
    began = time.perf_counter()
    for step in range(int(cfg.steps)):
        optimiser.zero_grad()
        loss = _loss(clip, params, model, settings, cfg.spp, seed * 1000 + step, cfg.resolution)
        loss.backward()
        optimiser.step()
        errors = params.errors(clip)
        trace.append(_relative_error(errors, start_errors))
        if converged_step is None and trace[-1] <= cfg.converge_fraction:
            converged_step, converged_seconds = step + 1, time.perf_counter() - began
    seconds = time.perf_counter() - began
    return {"start": start, "start_errors": start_errors, "errors": params.errors(clip), "trace": trace, "seconds": seconds,
            "converged_step": converged_step, "converged_seconds": converged_seconds}


def run(cfg: ShadingBenchConfig, progress=None) -> dict:
    """Every (light model x loss x space) combination; returns the report (rows, clip, config, seconds)."""
    from ponymitsuba.losses import ImageLossSettings

    cfg.validate()
    began = time.perf_counter()
    clip = _Clip(cfg)
    truth = clip.truth
    rows = []
    for model in cfg.models:
        with torch.no_grad():
            truth.images[model] = clip.render(model, cfg.resolution, cfg.target_spp, cfg.seed + 12345, truth.rotations, truth.root_rotation,
                                              truth.root_translation, truth.albedo, truth.light_value(model))
        for kind in cfg.kinds:
            for space in cfg.spaces:
                settings = ImageLossSettings(kind=kind, space=space, region=cfg.region, normalise="image").validate("bench shading")
                combo_began = time.perf_counter()
                fits = [_fit(clip, cfg, model, settings, s, cfg.seed * 100 + s) for s in range(int(cfg.starts))]
                first = _Params(truth, cfg, model, torch.Generator().manual_seed(cfg.seed * 100))  # the first start, again
                stats = _gradient_stats(clip, first, model, settings, cfg, cfg.seed * 100)
                row = {"model": model, "kind": kind, "space": space}
                for key in fits[0]["errors"]:
                    row[key] = sum(f["errors"][key] for f in fits) / len(fits)
                    row[f"{key}_start"] = sum(f["start_errors"][key] for f in fits) / len(fits)
                done = [f for f in fits if f["converged_step"] is not None]
                row["converged"] = f"{len(done)}/{len(fits)}"
                row["steps_to_converge"] = sum(f["converged_step"] for f in done) / len(done) if done else None
                row["seconds_to_converge"] = sum(f["converged_seconds"] for f in done) / len(done) if done else None
                row["seconds_per_step"] = sum(f["seconds"] for f in fits) / max(1, sum(int(cfg.steps) for _ in fits))
                row["relative_error"] = sum(f["trace"][-1] for f in fits) / len(fits)
                row["vertex_per_start"] = [f["errors"]["vertex"] for f in fits]
                row["vertex_std"] = _std(row["vertex_per_start"])
                row["relative_error_std"] = _std([f["trace"][-1] for f in fits])
                row["trace"] = [sum(f["trace"][i] for f in fits) / len(fits) for i in range(len(fits[0]["trace"]))]
                row.update(stats)
                row["seconds"] = time.perf_counter() - combo_began
                rows.append(row)
                if progress:
                    progress(row)
    return {"config": dataclasses.asdict(cfg), "clip": {"animal": "builtin:0", "gait": "gallop", "frames": clip.frames, "faces": int(clip.faces.shape[0])},
            "rows": rows, "differences": differences(rows), "seconds": time.perf_counter() - began}


def _std(values: list[float]) -> float | None:
    """Sample standard deviation (None below two values, where `statistics.stdev` raises)."""
    return statistics.stdev(values) if len(values) >= 2 else None


def differences(rows: list[dict], reference: tuple[str, str] = ("l1", "linear")) -> list[dict]:
    """Each row's final vertex error against the reference loss's row under the same light model, paired by start.

    `difference` is the mean over the starts of (row - reference); `standard_error` the standard deviation of the per-start
    differences / sqrt(starts) (None with one start); `beyond_noise` when |difference| > 2 standard errors.
    """
    out = []
    for row in rows:
        base = next((r for r in rows if r["model"] == row["model"] and (r["kind"], r["space"]) == reference), None)
        if base is None or base is row:
            continue
        paired = [a - b for a, b in zip(row["vertex_per_start"], base["vertex_per_start"])]
        mean = sum(paired) / len(paired)
        spread = _std(paired)
        error = None if spread is None else spread / math.sqrt(len(paired))
        out.append({"model": row["model"], "kind": row["kind"], "space": row["space"], "reference": "/".join(reference), "difference": mean,
                    "standard_error": error, "beyond_noise": None if error is None else abs(mean) > 2.0 * error})
    return out


def differences_table(report: dict) -> str:
    lines = ["| model | loss | space | vertex err - L1 linear's | standard error | beyond 2 s.e. |", "|---|---|---|---|---|---|"]
    for d in report.get("differences", []):
        error = "-" if d["standard_error"] is None else f"{d['standard_error']:.4f}"
        beyond = "-" if d["beyond_noise"] is None else ("yes" if d["beyond_noise"] else "no")
        lines.append(f"| {d['model']} | {d['kind']} | {d['space']} | {d['difference']:+.4f} | {error} | {beyond} |")
    return "\n".join(lines)


# --------------------------------------------------------------------------- outputs

_COLUMNS = [("model", "model", "{}"), ("kind", "loss", "{}"), ("space", "space", "{}"), ("vertex", "vertex err", "{:.4f}"),
            ("vertex_std", "± (starts)", "{:.4f}"),
            ("root_deg", "root deg", "{:.2f}"), ("bones_deg", "bones deg", "{:.2f}"), ("albedo", "albedo", "{:.4f}"),
            ("light_deg", "light deg", "{:.1f}"), ("roughness", "rough.", "{:.3f}"), ("relative_error", "rel. err", "{:.3f}"), ("converged", "conv.", "{}"),
            ("steps_to_converge", "steps", "{:.1f}"), ("seconds_to_converge", "s to conv.", "{:.1f}"), ("seconds_per_step", "s/step", "{:.2f}"),
            ("grad_noise", "grad noise", "{:.3f}"), ("grad_bias", "grad bias", "{:.3f}"), ("grad_cosine", "cos ref", "{:.3f}")]


def markdown_table(report: dict) -> str:
    lines = ["| " + " | ".join(title for _, title, _ in _COLUMNS) + " |", "|" + "---|" * len(_COLUMNS)]
    for row in report["rows"]:
        cells = []
        for key, _, fmt in _COLUMNS:
            value = row.get(key)
            cells.append("-" if value is None else fmt.format(value))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _write_plots(report: dict, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["rows"]
    models = list(dict.fromkeys(r["model"] for r in rows))
    kinds = list(dict.fromkeys(r["kind"] for r in rows))
    written = []
    figure, axes = plt.subplots(1, len(models), figsize=(6 * len(models), 4.5), squeeze=False)
    for ax, model in zip(axes[0], models):
        for row in (r for r in rows if r["model"] == model):
            ax.plot(row["trace"], label=f"{row['kind']} {row['space']}", color=f"C{kinds.index(row['kind']) % 10}",
                    linestyle="-" if row["space"] == "linear" else "--")
        ax.axhline(report["config"]["converge_fraction"], color="grey", linewidth=0.8)
        ax.set(title=f"{model}: mean relative error (dashed: sRGB)", xlabel="Adam step", ylabel="error / error at start", yscale="log")
        ax.legend(fontsize=7, ncol=2)
    figure.tight_layout()
    figure.savefig(out / "convergence.png", dpi=110)
    written.append("convergence.png")
    plt.close(figure)

    figure, ax = plt.subplots(figsize=(max(6, 0.5 * len(rows)), 4))
    labels = [f"{r['model']}\n{r['kind']}\n{r['space']}" for r in rows]
    ax.bar(range(len(rows)), [r["vertex"] for r in rows], color=["tab:blue" if r["space"] == "linear" else "tab:orange" for r in rows],
           yerr=[r.get("vertex_std") or 0.0 for r in rows], capsize=2, error_kw={"linewidth": 0.8})  # bars: sd over the starts
    ax.axhline(sum(r["vertex_start"] for r in rows) / len(rows), color="grey", linewidth=0.8, label="at the start")
    ax.set_xticks(range(len(rows)), labels, fontsize=6)
    ax.set(ylabel="mean vertex error (mesh units)", title="final vertex error, sd over the starts (blue: linear, orange: sRGB)")
    ax.legend()
    figure.tight_layout()
    figure.savefig(out / "final_errors.png", dpi=110)
    written.append("final_errors.png")
    plt.close(figure)

    figure, ax = plt.subplots(figsize=(6, 4.5))
    for row in rows:
        marker = {"shading": "o", "pbr": "s", "principled": "^", "envmap": "D"}.get(row["model"], "x")
        ax.scatter(row["grad_noise"], row["grad_bias"], marker=marker, color="tab:blue" if row["space"] == "linear" else "tab:orange")
        ax.annotate(f"{row['kind']}", (row["grad_noise"], row["grad_bias"]), fontsize=6)
    ax.set(xlabel="gradient noise (std / |mean|)", ylabel="gradient bias (|mean - ref| / |ref|)",
           title="gradients at the start (o shading, s pbr, ^ principled, D envmap; orange sRGB)", xscale="log", yscale="log")
    figure.tight_layout()
    figure.savefig(out / "noise_bias.png", dpi=110)
    written.append("noise_bias.png")
    plt.close(figure)
    return written


def write_outputs(report: dict, out: str | Path) -> list[str]:
    """shading_bench.json, shading_bench.md and the plots under `out`; the names written."""
    from ponymitsuba.io.atomic import write_text_atomic

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "shading_bench.json", json.dumps(report, indent=1))
    cfg = report["config"]
    header = (f"# Shading benchmark\n\n{report['clip']['frames']} frames of the built-in animal galloping, {cfg['resolution']} px, "
              f"{cfg['steps']} Adam steps (lr {cfg['lr']}) from {cfg['starts']} perturbed starts, spp {cfg['spp']}, loss region "
              f"{cfg['region']!r}; gradient noise and bias over {cfg['seeds']} seeds against spp {cfg['ref_spp']}. "
              f"Errors at the end, means over the starts; run time {report['seconds']:.0f} s.\n\n")
    noise = ("\n\n## Differences\n\nEach row's final vertex error minus the L1-linear row's under the same light model, paired by start "
             "(the same perturbation and render seeds); the standard error is that of the per-start differences.\n\n" + differences_table(report)
             if report.get("differences") else "")
    write_text_atomic(out / "shading_bench.md", header + markdown_table(report) + noise + "\n")
    return ["shading_bench.json", "shading_bench.md"] + _write_plots(report, out)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = ShadingBenchConfig()
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--out", default="out/bench-shading", help="folder of the JSON, Markdown and plots (default out/bench-shading)")
    parser.add_argument("--models", default=",".join(defaults.models), help="light models, comma-separated: shading, pbr, principled "
                        "(default shading,pbr)")
    parser.add_argument("--kinds", default=",".join(defaults.kinds), help="image losses, comma-separated (default all six)")
    parser.add_argument("--spaces", default=",".join(defaults.spaces), help="colour spaces, comma-separated (default linear,srgb)")
    for name in ("region", "frames", "resolution", "steps", "starts", "seeds", "spp", "target_spp", "ref_spp", "lr", "seed"):
        value = getattr(defaults, name)
        parser.add_argument(f"--{name.replace('_', '-')}", type=type(value), default=value, help=f"(default {value})")


def main(args: argparse.Namespace) -> int:
    torch.set_num_threads(1)
    cfg = ShadingBenchConfig(models=tuple(filter(None, args.models.split(","))), kinds=tuple(filter(None, args.kinds.split(","))),
                             spaces=tuple(filter(None, args.spaces.split(","))),
                             **{name: getattr(args, name) for name in ("region", "frames", "resolution", "steps", "starts", "seeds", "spp",
                                                                       "target_spp", "ref_spp", "lr", "seed")})

    def progress(row):
        if not args.json:
            print(f"  {row['model']} {row['kind']} {row['space']}: vertex error {row['vertex']:.4f} ({row['seconds']:.0f} s)", file=sys.stderr)

    report = run(cfg, progress)
    written = write_outputs(report, args.out)
    if args.json:
        print(json.dumps(report))
    else:
        print(markdown_table(report))
        if report["differences"]:
            print()
            print(differences_table(report))
        print(f"{report['seconds']:.0f} s; wrote {', '.join(written)} under {args.out}")
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m ponymitsuba.bench.shading", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
