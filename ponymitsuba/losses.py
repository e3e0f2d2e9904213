"""Loss terms of SPEC section 5: small pure functions on torch tensors.

Every reconstruction term returns one value per frame (shape [F]), so that a
caller can weigh frames (viewpoint hypotheses, SPEC section 6) before taking
the mean; regularisers return a scalar. Weights are not applied here: the
training stage multiplies each term by its configured weight (defaults in
`DEFAULT_WEIGHTS`, the public code's values).

Masks are [F, H, W] floats in [0, 1] (predicted: Mitsuba's soft alpha);
images [F, 3, H, W]. Two distance transforms of the target mask appear, both
in units of the image size (divided by the resolution R):

* `interior_distance_transform(mask)`: for each foreground pixel, the
  distance to the nearest background pixel (0 on the background). This is
  the DT of the public code's `mask_inv_dt_loss = (1 - M_pred) * DT`: it
  penalises missing coverage deep inside the target, weakly at its edges.
* the exterior DT (`ClipDataset`'s `dts`): for each background pixel, the
  distance to the nearest foreground pixel; the public code's
  `mask_dt_loss = M_pred * DT_exterior` (weight 0 by default).

The RGB term is `image_loss` (L1, L2, Charbonnier, SSIM / MS-SSIM, gradient-domain
L1; linear or sRGB; on the eroded mask intersection or the whole crop), configured
by `ImageLossSettings`; docs/losses.md is its reference.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage

from ponymitsuba.errors import InputError

__all__ = [
    "DEFAULT_WEIGHTS",
    "articulation_regulariser",
    "articulation_smoothness",
    "deformation_regulariser",
    "eroded_intersection",
    "exterior_distance_transform",
    "IMAGE_LOSS_KINDS",
    "ImageLossSettings",
    "hypothesis_score_loss",
    "image_loss",
    "interior_distance_transform",
    "kl_divergence",
    "mask_dt",
    "mask_inverse_dt",
    "mask_l2",
    "mask_two_sided_dt",
    "ms_ssim_window",
    "rgb_l1",
    "silhouette_chamfer",
    "solid_overlap",
    "teacher_loss",
    "tip_matching",
]

DEFAULT_WEIGHTS = {
    "mask": 10.0,
    "mask_inv_dt": 100.0,
    "mask_dt": 0.0,
    "rgb": 1.0,
    "kl": 0.001,
    "teacher": 5.0,
    "articulation_smooth": 1.0,
    "articulation_reg": 0.1,
    "deformation_reg": 10.0,
}
"""SPEC section 5 (public code) weights; teacher is 5 in stage-1 runs, 100 in stage 2."""


def _per_frame_mean(x: torch.Tensor) -> torch.Tensor:
    return x.reshape(x.shape[0], -1).mean(1)


def mask_l2(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """[F] mean over pixels of (M_pred - M_target)^2; pred, target [F, H, W]."""
    return _per_frame_mean((pred - target) ** 2)


def mask_inverse_dt(pred: torch.Tensor, interior_dt: torch.Tensor) -> torch.Tensor:
    """[F] mean over pixels of (1 - M_pred) * DT_interior(target) (see the module docstring)."""
    return _per_frame_mean((1.0 - pred) * interior_dt)


def mask_dt(pred: torch.Tensor, exterior_dt: torch.Tensor) -> torch.Tensor:
    """[F] mean over pixels of M_pred * DT_exterior(target): predicted coverage far from the target."""
    return _per_frame_mean(pred * exterior_dt)


def mask_two_sided_dt(pred: torch.Tensor, exterior_dt: torch.Tensor, interior_dt: torch.Tensor) -> torch.Tensor:
    """[F] mean over pixels of M_pred * DT_exterior + (1 - M_pred) * DT_interior: predicted coverage
    far from the target and target left uncovered deep inside, in one mean (`fit`'s distance term,
    both sides at one weight). Equal to `mask_dt` + `mask_inverse_dt` up to rounding (one mean of
    the sum, not the sum of two means)."""
    return _per_frame_mean(pred * exterior_dt + (1.0 - pred) * interior_dt)


def solid_overlap(pred_mask: torch.Tensor, target_mask: torch.Tensor) -> torch.Tensor:
    """[F, H, W] {0, 1}: pixels where the target (> 0.5) and the prediction (coverage > 0.5), each
    eroded by one pixel (3 x 3; outside the image counts as inside the mask), are both solid (no
    gradient): `fit`'s RGB region. Unlike `eroded_intersection` (the public code's: the prediction
    counts where its coverage is > 0, the intersection is eroded, the border is background)."""
    def erode(mask: torch.Tensor) -> torch.Tensor:  # max_pool2d pads with -inf: the border never erodes
        return -F.max_pool2d(-mask[:, None], 3, stride=1, padding=1)[:, 0]

    return erode(target_mask) * erode((pred_mask.detach() > 0.5).float())


def eroded_intersection(pred_mask: torch.Tensor, target_mask: torch.Tensor, erode: int = 1) -> torch.Tensor:
    """[F, H, W] {0, 1}: pixels covered by both masks, eroded by `erode` pixels (no gradient).

    As the public code: the prediction counts where its coverage is > 0, the
    target where it is > 0.5; a pixel survives the erosion when its whole
    (2 erode + 1)^2 neighbourhood is in the intersection, so colours at the
    anti-aliased silhouette edge (part background) are left out.
    """
    both = ((pred_mask.detach() > 0.0) & (target_mask > 0.5)).float()
    if erode > 0:
        k = 2 * erode + 1
        # min-pooling of {0,1} = -max_pool(-x); outside the image counts as background
        both = -F.max_pool2d(-F.pad(both[:, None], (erode,) * 4, value=0.0), k, stride=1)[:, 0]
    return both


def rgb_l1(pred_rgb: torch.Tensor, target_rgb: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """[F] mean over pixels and channels of |I_pred - I_target| * weight.

    pred_rgb, target_rgb [F, 3, H, W]; weight [F, H, W], usually
    `eroded_intersection`. As in the public code the mean runs over every
    pixel (not only the weighted ones), so a frame's term scales with the
    animal's area in the crop.
    """
    return _per_frame_mean((pred_rgb - target_rgb).abs() * weight[:, None])


def articulation_smoothness(angles: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """Scalar MSE of consecutive articulation velocities over a clip.

    angles [N, K, ...] (N clips of K frames, e.g. [N, K, 20, 3] bone Euler
    angles), or with `dim` 0 one clip [K, ...] (`fit`'s); velocity v_t =
    a_{t+1} - a_t along the frames; the loss is mean((v_{t+1} - v_t)^2),
    i.e. it penalises acceleration, not steady motion. 0 for clips of fewer
    than 3 frames.
    """
    frames = angles.shape[dim]
    if frames < 3:
        return angles.sum() * 0.0
    velocity = angles.narrow(dim, 1, frames - 1) - angles.narrow(dim, 0, frames - 1)
    return ((velocity.narrow(dim, 1, frames - 2) - velocity.narrow(dim, 0, frames - 2)) ** 2).mean()


def articulation_regulariser(angles: torch.Tensor) -> torch.Tensor:
    """Scalar mean(xi^2) over every bone angle (radians)."""
    return (angles ** 2).mean()


def deformation_regulariser(offsets: torch.Tensor) -> torch.Tensor:
    """Scalar mean(dV^2) over the per-vertex shape offsets [..., V, 3]."""
    return (offsets ** 2).mean()


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """Scalar -0.5 * mean over samples of sum over the last dim of (1 + logvar - mu^2 - exp(logvar))."""
    return (-0.5 * (1.0 + logvar - mu ** 2 - logvar.exp()).sum(-1)).mean()


def teacher_loss(student: torch.Tensor, teacher: torch.Tensor) -> torch.Tensor:
    """Scalar MSE between the student's rotations and the teacher's, with no gradient into the teacher."""
    return ((student - teacher.detach()) ** 2).mean()


def hypothesis_score_loss(predicted_loss: torch.Tensor, actual_loss: torch.Tensor) -> torch.Tensor:
    """Scalar MSE between each viewpoint hypothesis' predicted loss and the loss it got (detached).

    The public code's `logit_loss`: the viewpoint head scores a hypothesis by
    the reconstruction loss it expects to get; the best hypothesis is the
    one with the lowest prediction.
    """
    return ((predicted_loss - actual_loss.detach()) ** 2).mean()


def silhouette_chamfer(points_uv: torch.Tensor, target_uv: torch.Tensor, exterior_dt: torch.Tensor, image_size: int) -> torch.Tensor:
    """[F, H] a cheap, renderer-free silhouette distance between projected mesh points and a target mask.

    Ours (beyond the public code): scores every viewpoint hypothesis without
    rendering it. points_uv [F, H, P, 2]: projected (sub-sampled) mesh
    vertices in pixels; target_uv [F, M, 2]: pixels sampled on the target
    mask; exterior_dt [F, R, R]: the target's exterior DT (/ R). The value is

        mean_p DT_exterior(point_p) + mean_m min_p |target_m - point_p| / R

    (points outside the target, plus target left uncovered; both in units of
    the image size; points outside the image take the DT at the border).
    It is 0 when every point lies on the target and every target pixel has
    a point on it.
    """
    frames, hypotheses, count = points_uv.shape[:3]
    grid = (points_uv / image_size * 2.0 - 1.0).reshape(frames, hypotheses * count, 1, 2)
    outside = F.grid_sample(exterior_dt[:, None], grid.to(exterior_dt.dtype), mode="bilinear", padding_mode="border", align_corners=False)
    outside = outside.view(frames, hypotheses, count).mean(-1)  # [F, H]
    targets = target_uv[:, None].expand(-1, hypotheses, -1, -1).reshape(frames * hypotheses, -1, 2)  # [F H, M, 2]
    points = points_uv.reshape(frames * hypotheses, count, 2)
    # The nearest point of every target is found without autograd; only the distance to it is differentiated.
    # The same value and gradient as min over a differentiable cdist (min's gradient flows to its argmin alone),
    # without cdist's backward over all F H x M x P pairs (10x faster a refinement step).
    with torch.no_grad():
        nearest = torch.cdist(targets.detach(), points.detach()).argmin(-1)  # [F H, M]
    closest = points.gather(1, nearest[..., None].expand(-1, -1, 2))  # [F H, M, 2]
    # clamped: the gradient of a distance of exactly 0 is 0, not NaN
    distances = (targets - closest).square().sum(-1).clamp_min(1e-12).sqrt()
    uncovered = distances.mean(-1).view(frames, hypotheses) / image_size
    return outside + uncovered


def tip_matching(points: torch.Tensor, tips: torch.Tensor, image_size: int, eps: float = 0.5) -> torch.Tensor:
    """[T] the distance from every tip of a frame's target silhouette to the predicted point matched to it.

    Ours (beyond the public code): points [T, P, 2] are projected end points of the mesh (hooves,
    nose, tail tip; pixels), tips [T, K, 2] the target's `silhouette_tips` (pixels; rows of NaN
    where a frame has fewer than K). Each frame's tips and points are matched one to one by least
    total distance (`linear_sum_assignment`, without autograd; points left over, e.g. a hoof hidden
    behind another leg, cost nothing), and the value is the sum over the tips of the matched
    distance, in units of the image size, made smooth within `eps` pixels (sqrt(d^2 + eps^2) - eps).
    A target leg that no predicted leg covers thus pulls the leg matched to it across, with a force
    that does not fade with the distance.
    """
    from scipy.optimize import linear_sum_assignment

    if points.ndim != 3 or points.shape[-1] != 2 or tips.ndim != 3 or tips.shape[0] != points.shape[0] or tips.shape[-1] != 2:
        raise ValueError(f"tip_matching: points must be [T, P, 2] and tips [T, K, 2], got {tuple(points.shape)} and {tuple(tips.shape)}")
    tips = tips.to(points.dtype)
    present = ~torch.isnan(tips[..., 0])  # [T, K]
    if not present.any():  # also no tips at all (K = 0)
        return points.new_zeros(points.shape[0])
    filled = torch.where(present[..., None], tips, torch.zeros_like(tips))
    with torch.no_grad():
        distances = torch.cdist(filled, points.detach()).numpy()  # [T, K, P]
    counts = present.sum(1).tolist()
    match = np.zeros(tips.shape[:2], dtype=np.int64)  # [T, K]: the point matched to each tip (0 for absent tips)
    for frame, count in enumerate(counts):
        if count:
            rows, cols = linear_sum_assignment(distances[frame, :count])  # tips come first in each frame
            match[frame, rows] = cols
    matched = points.gather(1, torch.as_tensor(match)[..., None].expand(-1, -1, 2))  # [T, K, 2]
    distance = ((filled - matched).square().sum(-1) + eps * eps).sqrt() - eps
    return (distance * present).sum(1) / image_size


def exterior_distance_transform(masks: torch.Tensor) -> torch.Tensor:
    """Distance of each background pixel to the nearest foreground pixel, divided by the width (`ClipDataset`'s
    "dts"): masks [..., H, W] (foreground > 0.5) -> same shape, float32, 0 on the foreground."""
    array = np.asarray(masks.detach().cpu(), dtype=np.float32) > 0.5
    flat = array.reshape((-1,) + array.shape[-2:])
    out = np.stack([ndimage.distance_transform_edt(~mask) / array.shape[-1] for mask in flat]).astype(np.float32)
    return torch.from_numpy(out.reshape(array.shape))


def interior_distance_transform(masks: torch.Tensor) -> torch.Tensor:
    """Distance of each foreground pixel to the nearest background pixel, divided by the width.

    masks [..., H, W] (foreground > 0.5) -> same shape, float32, 0 on the
    background; a foreground pixel next to the background gets 1 / W. A mask
    with no background at all gets the distance to the image border (the
    image is treated as surrounded by background).
    """
    array = np.asarray(masks.detach().cpu(), dtype=np.float32) > 0.5
    flat = array.reshape((-1,) + array.shape[-2:])
    width = array.shape[-1]
    out = np.empty(flat.shape, dtype=np.float32)
    for i, mask in enumerate(flat):
        padded = np.pad(mask, 1, constant_values=False)
        out[i] = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] / width
    return torch.from_numpy(out.reshape(array.shape))


# --------------------------------------------------------------------------- image losses

IMAGE_LOSS_KINDS = ("l1", "l2", "charbonnier", "ssim", "ms_ssim", "gradient")
"""The image distances `image_loss` knows (see `ImageLossSettings.kind`)."""
IMAGE_LOSS_SPACES = ("linear", "srgb")
IMAGE_LOSS_REGIONS = ("mask", "full")
IMAGE_LOSS_NORMALISE = ("image", "region")


@dataclass
class ImageLossSettings:
    """Which image distance `image_loss` computes, in which colour space, over which pixels.

    The defaults are stage 1's RGB term as it always was (L1 of linear colours on the eroded
    mask intersection, mean over every pixel of the crop)."""

    kind: str = "l1"
    """"l1" |d|, "l2" d^2, "charbonnier" sqrt(d^2 + eps^2) - eps, "ssim" 1 - SSIM, "ms_ssim" 1 - MS-SSIM
    (both from pytorch-msssim, data range 1), "gradient" L1 of the finite-difference image gradients
    (horizontal and vertical neighbours' differences)."""

    space: str = "linear"
    """Colour space the distance is taken in: "linear" (the renderer's and the data's) or "srgb"
    (both images through the sRGB transfer function, clamped to [0, 1]: dark errors weigh more)."""

    region: str = "mask"
    """"mask": only pixels of the (eroded) intersection of the predicted and target masks count
    (`eroded_intersection`, or the caller's `weight`); "full": the whole crop, the prediction
    (premultiplied) and the target (straight, under its mask) both composited over `background`."""

    normalise: str = "image"
    """"image": the weighted sum divided by every pixel of the crop (the public code's: a frame's
    term scales with the animal's area); "region": divided by the region's weight (a mean over
    the region's pixels; `fit`'s). For SSIM kinds "region" divides 1 - SSIM by the region's
    fraction of the crop (approximate: SSIM windows straddle the region's edge)."""

    erode: int = 1
    """Erosion (pixels) of the mask intersection (region "mask" without a caller's weight)."""

    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Linear RGB composited behind both images for region "full"."""

    charbonnier_eps: float = 1e-3
    """eps of the Charbonnier distance (a smooth L1: quadratic below eps)."""

    ssim_window: int = 11
    """Side of SSIM's Gaussian window (odd; sigma 1.5). MS-SSIM (five scales, four halvings) takes the largest
    odd window up to this that its coarsest scale allows (`ms_ssim_window`): 3 at 64 px, 7 at 128 px."""

    def validate(self, what: str = "image loss") -> ImageLossSettings:
        """Raise `InputError` naming the field when a name or a value is unknown; returns self."""
        for name, allowed in (("kind", IMAGE_LOSS_KINDS), ("space", IMAGE_LOSS_SPACES), ("region", IMAGE_LOSS_REGIONS), ("normalise", IMAGE_LOSS_NORMALISE)):
            value = getattr(self, name)
            if value not in allowed:
                raise InputError(f"{what}: unknown {name} {value!r}; one of {', '.join(allowed)}")
        if int(self.erode) < 0:
            raise InputError(f"{what}: erode must be >= 0, got {self.erode}")
        if not (self.charbonnier_eps > 0 and math.isfinite(self.charbonnier_eps)):
            raise InputError(f"{what}: charbonnier_eps must be positive, got {self.charbonnier_eps}")
        if int(self.ssim_window) < 1 or int(self.ssim_window) % 2 == 0:
            raise InputError(f"{what}: ssim_window must be odd and >= 1, got {self.ssim_window}")
        if len(tuple(self.background)) != 3 or not all(math.isfinite(float(b)) for b in self.background):
            raise InputError(f"{what}: background must be three finite numbers, got {self.background!r}")
        return self


def _check_finite(name: str, x: torch.Tensor) -> None:
    bad = ~torch.isfinite(x.detach())
    if bool(bad.any()):
        nan = int(torch.isnan(x.detach()).sum())
        raise InputError(f"image_loss: {name} has {nan} NaN and {int(bad.sum()) - nan} infinite values (shape {list(x.shape)})")


def srgb_encode(linear: torch.Tensor) -> torch.Tensor:
    """The sRGB transfer function of linear values, clamped to [0, 1] (`ponymitsuba.model.encoder.srgb_encode`)."""
    from ponymitsuba.model.encoder import srgb_encode as encode

    return encode(linear)


def ms_ssim_window(size: int, window: int = 11) -> int:
    """The largest odd Gaussian window <= `window` that pytorch-msssim's MS-SSIM takes on a crop whose smaller side
    is `size` (it asserts size > 16 (window - 1), for its four halvings): 3 at 64 px, 7 at 128 px, 11 from 161 px;
    1 (no MS-SSIM possible with a real window) up to 32 px."""
    window = int(window) if int(window) % 2 else int(window) - 1
    while window > 1 and not size > 16 * (window - 1):
        window -= 2
    return max(window, 1)


def _ssim_values(pred: torch.Tensor, target: torch.Tensor, cfg: ImageLossSettings) -> torch.Tensor:
    """[F] SSIM or MS-SSIM (pytorch-msssim, its five scales) of [F, C, H, W] images with values in [0, 1]."""
    import pytorch_msssim

    if cfg.kind == "ssim":
        return pytorch_msssim.ssim(pred, target, data_range=1.0, size_average=False, win_size=int(cfg.ssim_window))
    window = ms_ssim_window(min(pred.shape[-2:]), int(cfg.ssim_window))
    if window < 3:
        raise InputError(f"image_loss: ms_ssim needs a crop larger than 32 px (its window >= 3 through four halvings), "
                         f"got {list(pred.shape[-2:])}; use kind 'ssim'")
    return pytorch_msssim.ms_ssim(pred, target, data_range=1.0, size_average=False, win_size=window)


def image_loss(pred: torch.Tensor, target: torch.Tensor, pred_mask: torch.Tensor, target_mask: torch.Tensor,
               settings: ImageLossSettings | None = None, *, weight: torch.Tensor | None = None, **fields) -> torch.Tensor:
    """[F] one image distance per frame, as `settings` (any of its fields may be given by name instead).

    pred [F, C, H, W]: rendered colours, premultiplied by the render's coverage (Mitsuba's, over
    black), linear RGB; target [F, C, H, W]: the frames' linear colours (straight); pred_mask,
    target_mask [F, H, W] in [0, 1]. weight [F, H, W] (optional, region "mask" only): the region's
    per-pixel weights instead of `eroded_intersection(pred_mask, target_mask, settings.erode)`
    (no gradient flows through it). Unknown names, shape mismatches and NaN or infinite inputs
    raise `InputError`.

        image_loss(pred, target, pm, tm)                              # stage 1's L1 (the defaults)
        image_loss(pred, target, pm, tm, kind="ssim", space="srgb")   # 1 - SSIM of sRGB colours
    """
    if settings is None:
        settings = ImageLossSettings()
    if fields:
        known = {f.name for f in dataclasses.fields(ImageLossSettings)}
        unknown = sorted(set(fields) - known)
        if unknown:
            raise InputError(f"image_loss: unknown setting {', '.join(unknown)}; the settings are {', '.join(sorted(known))}")
        settings = dataclasses.replace(settings, **fields)
    cfg = settings.validate("image_loss")
    if pred.dim() != 4 or pred.shape != target.shape:
        raise InputError(f"image_loss: pred and target must both be [F, C, H, W], got {list(pred.shape)} and {list(target.shape)}")
    frames, channels, height, width = pred.shape
    for name, mask in (("pred_mask", pred_mask), ("target_mask", target_mask)) + ((("weight", weight),) if weight is not None else ()):
        if tuple(mask.shape) != (frames, height, width):
            raise InputError(f"image_loss: {name} must be [F, H, W] = {[frames, height, width]}, got {list(mask.shape)}")
    for name, x in (("pred", pred), ("target", target), ("pred_mask", pred_mask), ("target_mask", target_mask)) + ((("weight", weight),) if weight is not None else ()):
        _check_finite(name, x)

    if cfg.region == "full":
        colour = [float(b) for b in cfg.background]
        background = pred.new_tensor(colour if channels == 3 else [sum(colour) / 3.0] * channels).view(1, channels, 1, 1)
        pred = pred + (1.0 - pred_mask[:, None]) * background
        target = target * target_mask[:, None] + (1.0 - target_mask[:, None]) * background
        w = torch.ones_like(pred_mask)
    else:
        w = (eroded_intersection(pred_mask, target_mask, int(cfg.erode)) if weight is None else weight).detach().to(pred.dtype)
    if cfg.space == "srgb":
        pred, target = srgb_encode(pred), srgb_encode(target)

    if cfg.kind in ("ssim", "ms_ssim"):
        if cfg.region == "mask":
            pred = target + w[:, None] * (pred - target)  # outside the region both images agree
        loss = 1.0 - _ssim_values(pred, target, cfg)
        if cfg.normalise == "region":
            loss = loss / _per_frame_mean(w).clamp_min(1.0 / (height * width))
        return loss
    if cfg.kind == "gradient":
        dx = ((pred[..., :, 1:] - pred[..., :, :-1]) - (target[..., :, 1:] - target[..., :, :-1])).abs()  # [F, C, H, W-1]
        dy = ((pred[..., 1:, :] - pred[..., :-1, :]) - (target[..., 1:, :] - target[..., :-1, :])).abs()  # [F, C, H-1, W]
        wx, wy = w[:, :, 1:] * w[:, :, :-1], w[:, 1:, :] * w[:, :-1, :]  # a difference counts where both pixels do
        total = (dx * wx[:, None]).sum((1, 2, 3)) + (dy * wy[:, None]).sum((1, 2, 3))
        if cfg.normalise == "image":
            return total / (channels * height * width)
        return total / (channels * w.sum((1, 2)).clamp_min(1.0))
    difference = pred - target
    if cfg.kind == "l1":
        error = difference.abs()
    elif cfg.kind == "l2":
        error = difference ** 2
    else:  # charbonnier
        eps = float(cfg.charbonnier_eps)
        error = (difference ** 2 + eps ** 2).sqrt() - eps
    if cfg.normalise == "image":
        return _per_frame_mean(error * w[:, None])  # rgb_l1's formula exactly
    # fit's formula exactly: the channels' mean per pixel, summed over the region, over its weight
    return (error.sum(1) * w / channels).sum((1, 2)) / w.sum((1, 2)).clamp_min(1.0)
