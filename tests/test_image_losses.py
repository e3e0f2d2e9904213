"""`losses.image_loss`: every kind, space and region on hand-computed tiny images; the defaults are the old terms."""

import math

import pytest
import pytorch_msssim
import torch

from ponymitsuba import losses as L
from ponymitsuba.errors import InputError


def _ones(frames=1, size=2):
    return torch.ones(frames, size, size)


def _srgb(x: float) -> float:
    return 12.92 * x if x <= 0.0031308 else 1.055 * x ** (1 / 2.4) - 0.055


def test_pointwise_kinds_on_a_2x2_image():
    pred = torch.zeros(1, 3, 2, 2)
    target = torch.zeros(1, 3, 2, 2)
    target[0, :, 0, 0] = torch.tensor([0.3, 0.6, 0.9])
    target[0, 0, 1, 1] = -0.2
    kw = dict(erode=0)  # full masks, no erosion: every pixel counts
    # 12 values: 0.3, 0.6, 0.9, 0.2 differences and 8 zeros
    assert L.image_loss(pred, target, _ones(), _ones(), kind="l1", **kw).item() == pytest.approx(2.0 / 12)
    assert L.image_loss(pred, target, _ones(), _ones(), kind="l2", **kw).item() == pytest.approx((0.09 + 0.36 + 0.81 + 0.04) / 12)
    eps = 0.1
    charb = sum(math.sqrt(d * d + eps * eps) - eps for d in (0.3, 0.6, 0.9, 0.2)) / 12
    assert L.image_loss(pred, target, _ones(), _ones(), kind="charbonnier", charbonnier_eps=eps, **kw).item() == pytest.approx(charb)
    assert L.image_loss(target, target, _ones(), _ones(), kind="charbonnier", **kw).item() == 0.0


def test_normalise_image_against_region():
    pred = torch.zeros(1, 3, 2, 2)
    target = torch.full((1, 3, 2, 2), 0.5)
    weight = torch.tensor([[[1.0, 1.0], [0.0, 0.0]]])
    # image: 2 pixels x 3 channels x 0.5 over 12 values; region: the mean over the 2 weighted pixels
    image = L.image_loss(pred, target, _ones(), _ones(), weight=weight)
    region = L.image_loss(pred, target, _ones(), _ones(), weight=weight, normalise="region")
    assert image.item() == pytest.approx(3.0 / 12) and region.item() == pytest.approx(0.5)


def test_srgb_space():
    pred = torch.full((1, 3, 2, 2), 0.5)
    target = torch.zeros(1, 3, 2, 2)
    value = L.image_loss(pred, target, _ones(), _ones(), space="srgb", erode=0).item()
    assert value == pytest.approx(_srgb(0.5))  # about 0.7354: dark errors weigh more than in linear (0.5)


def test_mask_region_is_the_eroded_intersection():
    pred = torch.zeros(1, 3, 5, 5)
    target = torch.ones(1, 3, 5, 5)
    pred_mask = torch.zeros(1, 5, 5)
    pred_mask[0, 1:4, 1:4] = 0.3
    target_mask = torch.zeros(1, 5, 5)
    target_mask[0, 1:4, :] = 1.0
    # only the centre pixel survives the 1-pixel erosion (see test_losses.test_eroded_intersection)
    assert L.image_loss(pred, target, pred_mask, target_mask).item() == pytest.approx(3.0 / 75)
    assert L.image_loss(pred, target, pred_mask, target_mask, normalise="region").item() == pytest.approx(1.0)


def test_full_region_composites_the_background():
    pred = torch.zeros(1, 3, 2, 2)
    pred[0, :, 0, 0] = 0.4  # premultiplied colour where the render covers
    pred_mask = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])
    target = torch.ones(1, 3, 2, 2)  # straight colour; its own background (1) is replaced by ours
    target_mask = torch.tensor([[[1.0, 1.0], [0.0, 0.0]]])
    bg = (0.2, 0.2, 0.2)
    # composites: pred [0.4, 0.2; 0.2, 0.2], target [1, 1; 0.2, 0.2]: differences 0.6, 0.8 in each channel
    value = L.image_loss(pred, target, pred_mask, target_mask, region="full", background=bg).item()
    assert value == pytest.approx(3 * (0.6 + 0.8) / 12)


def test_gradient_kind_by_hand():
    pred = torch.tensor([[[[0.0, 1.0], [2.0, 3.0]]]])  # one channel
    target = torch.zeros_like(pred)
    # horizontal differences 1, 1; vertical 2, 2: 6 over 4 pixels
    assert L.image_loss(pred, target, _ones(), _ones(), kind="gradient", erode=0).item() == pytest.approx(1.5)
    assert L.image_loss(pred + 7.0, pred, _ones(), _ones(), kind="gradient", erode=0).item() == 0.0  # an offset has no gradient
    weight = torch.tensor([[[1.0, 1.0], [1.0, 0.0]]])
    # without pixel (1, 1): the top pair (1) and the left pair (2)
    assert L.image_loss(pred, target, _ones(), _ones(), kind="gradient", weight=weight).item() == pytest.approx(3.0 / 4)
    assert L.image_loss(pred, target, _ones(), _ones(), kind="gradient", weight=weight, normalise="region").item() == pytest.approx(1.0)


def test_ssim_window_one_by_hand():
    # a 1-pixel window: no variance, so SSIM is the mean of (2xy + C1) / (x^2 + y^2 + C1)
    pred = torch.tensor([[[[0.2, 0.4], [0.6, 0.8]]]])
    target = torch.tensor([[[[0.2, 0.0], [0.3, 1.0]]]])
    c1 = 0.01 ** 2
    expected = sum((2 * x * y + c1) / (x * x + y * y + c1) for x, y in ((0.2, 0.2), (0.4, 0.0), (0.6, 0.3), (0.8, 1.0))) / 4
    value = L.image_loss(pred, target, _ones(), _ones(), kind="ssim", region="full", ssim_window=1).item()
    assert value == pytest.approx(1.0 - expected, rel=1e-5)


def test_ssim_and_ms_ssim_against_the_package():
    generator = torch.Generator().manual_seed(0)
    a = torch.rand(2, 3, 64, 64, generator=generator)
    b = (a + 0.1 * torch.randn(2, 3, 64, 64, generator=generator)).clamp(0, 1)
    ones = _ones(2, 64)
    assert torch.allclose(L.image_loss(a, a, ones, ones, kind="ssim", region="full"), torch.zeros(2), atol=1e-6)
    assert torch.allclose(L.image_loss(a, a, ones, ones, kind="ms_ssim", region="full"), torch.zeros(2), atol=1e-5)
    ssim = pytorch_msssim.ssim(a, b, data_range=1.0, size_average=False)
    assert torch.allclose(L.image_loss(a, b, ones, ones, kind="ssim", region="full"), 1.0 - ssim)
    ms = pytorch_msssim.ms_ssim(a, b, data_range=1.0, size_average=False, win_size=3)  # the window 64 px allows
    assert torch.allclose(L.image_loss(a, b, ones, ones, kind="ms_ssim", region="full"), 1.0 - ms, atol=1e-6)
    assert L.image_loss(a, b, ones, ones, kind="ssim", region="full").min() > 0.05  # noise lowers SSIM


def test_ms_ssim_window():
    assert [L.ms_ssim_window(s) for s in (32, 33, 64, 128, 160, 161, 512)] == [1, 3, 3, 7, 9, 11, 11]
    assert L.ms_ssim_window(512, 8) == 7
    small = torch.rand(1, 3, 32, 32)
    with pytest.raises(InputError, match="ms_ssim needs a crop larger than 32 px"):
        L.image_loss(small, small, _ones(1, 32), _ones(1, 32), kind="ms_ssim", region="full")


def test_ssim_mask_region_only_sees_the_region():
    generator = torch.Generator().manual_seed(1)
    target = torch.rand(1, 3, 24, 24, generator=generator)
    pred = torch.rand(1, 3, 24, 24, generator=generator).requires_grad_(True)
    weight = torch.zeros(1, 24, 24)
    weight[0, 8:16, 8:16] = 1.0
    loss = L.image_loss(pred, target, _ones(1, 24), _ones(1, 24), kind="ssim", weight=weight)
    loss.sum().backward()
    assert loss.item() > 0 and (pred.grad[0, :, weight[0] == 0] == 0).all() and (pred.grad[0, :, weight[0] == 1] != 0).any()
    inside = target.clone()
    inside[..., 8:16, 8:16] = pred.detach()[..., 8:16, 8:16]
    outside_only = L.image_loss(inside, target, _ones(1, 24), _ones(1, 24), kind="ssim", weight=weight)
    assert outside_only.item() == pytest.approx(loss.item())  # what the prediction does outside the region is ignored
    region = L.image_loss(pred.detach(), target, _ones(1, 24), _ones(1, 24), kind="ssim", weight=weight, normalise="region")
    assert region.item() == pytest.approx(loss.item() * 576 / 64)


@pytest.mark.parametrize("settings", [
    dict(kind="l2"), dict(kind="charbonnier"), dict(kind="gradient"), dict(kind="l2", space="srgb"),
    dict(kind="l1", region="full", background=(0.3, 0.2, 0.1)), dict(kind="ssim", ssim_window=3, region="full"),
])
def test_gradcheck(settings):
    generator = torch.Generator().manual_seed(2)
    pred = (0.1 + 0.8 * torch.rand(1, 3, 6, 6, generator=generator, dtype=torch.float64)).requires_grad_(True)
    target = 0.1 + 0.8 * torch.rand(1, 3, 6, 6, generator=generator, dtype=torch.float64)
    pred_mask = torch.ones(1, 6, 6, dtype=torch.float64)
    pred_mask[0, 0] = 0.5
    ones = torch.ones(1, 6, 6, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda p: L.image_loss(p, target, pred_mask, ones, **settings), (pred,))


def test_errors_name_the_problem():
    x, m = torch.rand(1, 3, 4, 4), _ones(1, 4)
    with pytest.raises(InputError, match="unknown kind 'l3'"):
        L.image_loss(x, x, m, m, kind="l3")
    with pytest.raises(InputError, match="unknown space 'lab'"):
        L.image_loss(x, x, m, m, space="lab")
    with pytest.raises(InputError, match="unknown region 'box'"):
        L.image_loss(x, x, m, m, region="box")
    with pytest.raises(InputError, match="unknown setting colour"):
        L.image_loss(x, x, m, m, colour="srgb")
    bad = x.clone()
    bad[0, 1, 2, 3] = float("nan")
    with pytest.raises(InputError, match="pred has 1 NaN"):
        L.image_loss(bad, x, m, m)
    with pytest.raises(InputError, match="target_mask has 1 NaN"):
        L.image_loss(x, x, m, torch.where(m > 0, m, m).index_put((torch.tensor([0]), torch.tensor([0]), torch.tensor([0])), torch.tensor(float("nan"))))
    with pytest.raises(InputError, match="pred_mask must be"):
        L.image_loss(x, x, _ones(1, 3), m)


def test_defaults_are_stage1s_old_term():
    generator = torch.Generator().manual_seed(3)
    pred = torch.rand(4, 3, 16, 16, generator=generator)
    target = torch.rand(4, 3, 16, 16, generator=generator)
    pred_mask = (torch.rand(4, 16, 16, generator=generator) > 0.2).float() * 0.9
    target_mask = (torch.rand(4, 16, 16, generator=generator) > 0.1).float()
    old = L.rgb_l1(pred, target, L.eroded_intersection(pred_mask, target_mask, 1))
    assert torch.equal(L.image_loss(pred, target, pred_mask, target_mask), old)
    old_srgb = L.rgb_l1(L.srgb_encode(pred), L.srgb_encode(target), L.eroded_intersection(pred_mask, target_mask, 1))
    assert torch.equal(L.image_loss(pred, target, pred_mask, target_mask, space="srgb"), old_srgb)

    from ponymitsuba.train.stage1 import Stage1LossConfig

    assert Stage1LossConfig().image_loss_settings() == L.ImageLossSettings()
    with pytest.raises(InputError, match="losses: unknown kind 'huber'"):
        Stage1LossConfig(rgb_kind="huber").image_loss_settings()


def test_fit_default_is_its_old_term():
    from ponymitsuba.train.fit import FitConfig, Targets, image_terms

    generator = torch.Generator().manual_seed(4)
    image = torch.rand(3, 12, 12, 4, generator=generator)
    image[..., 3] = (image[..., 3] > 0.3).float() * image[..., 3]
    targets = Targets(masks=(torch.rand(3, 12, 12, generator=generator) > 0.2).float(), dts=torch.rand(3, 2, 12, 12, generator=generator),
                      images=torch.rand(3, 12, 12, 3, generator=generator), resolution=12)
    per_frame, terms = image_terms(image, targets, FitConfig(), shade=True)

    def erode(mask):  # 3 x 3, the border never erodes: the formula fit used before image_loss
        return -torch.nn.functional.max_pool2d(-mask[:, None], 3, stride=1, padding=1)[:, 0]

    overlap = erode(targets.masks) * erode((image[..., 3] > 0.5).float())
    assert torch.equal(L.solid_overlap(image[..., 3], targets.masks), overlap)
    old = ((image[..., :3] - targets.images).abs().sum(-1) * overlap / 3.0).sum((1, 2)) / overlap.sum((1, 2)).clamp_min(1.0)
    assert torch.equal(terms["rgb"], old)
    # the mask and distance terms as fit wrote them before they moved to `losses`
    alpha = image[..., 3]
    assert torch.equal(terms["mask"], ((alpha - targets.masks) ** 2).mean((1, 2)))
    assert torch.equal(terms["dt"], (alpha * targets.dts[:, 0] + (1.0 - alpha) * targets.dts[:, 1]).mean((1, 2)))
    assert torch.equal(per_frame, 10.0 * terms["mask"] + 100.0 * terms["dt"] + terms["rgb"])
    _, ssim_terms = image_terms(image, targets, FitConfig(rgb_kind="ssim", rgb_region="full"), shade=True)
    assert ssim_terms["rgb"].shape == (3,)
    with pytest.raises(InputError, match="fit: unknown space 'xyz'"):
        FitConfig(rgb_space="xyz").validate()
