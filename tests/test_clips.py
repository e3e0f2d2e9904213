"""Video data (ponymitsuba.data.clips): layouts, square crops, distance transforms, clips, bad input."""

import math
import warnings

import numpy as np
import pytest
import torch
from PIL import Image

from ponymitsuba.data.clips import (
    ClipDataConfig,
    ClipDataset,
    SkippedFrameWarning,
    crop_to_full,
    full_to_crop,
    load_sequence,
    sequence_folders,
)
from ponymitsuba.errors import InputError
from ponymitsuba.io.images import srgb8_to_linear
from ponymitsuba.shared_data import shared_data_dir

W, H = 160, 120
RADIUS = 18.0
DISC_RGB = (200, 120, 40)
MARK_RGB = (0, 255, 0)
BACK_RGB = (30, 60, 90)


def _centre(t):
    return 70.0 + 3.0 * t, 55.0 + 1.0 * t


def _mark(t):
    cx, cy = _centre(t)
    return cx + 8.0, cy - 6.0


def _render(t, to_full, size):
    """A disc (with a green marker square in it) seen through a file whose pixel (a, b) lies at to_full."""
    ox, oy, sx, sy = to_full
    a, b = np.meshgrid(np.arange(size[0]) + 0.5, np.arange(size[1]) + 0.5)
    x, y = ox + sx * a, oy + sy * b
    cx, cy = _centre(t)
    mx, my = _mark(t)
    disc = (x - cx) ** 2 + (y - cy) ** 2 <= RADIUS**2
    mark = (np.abs(x - mx) <= 3.0) & (np.abs(y - my) <= 3.0)
    rgb = np.empty(disc.shape + (3,), np.uint8)
    rgb[:] = BACK_RGB
    rgb[disc] = DISC_RGB
    rgb[mark] = MARK_RGB
    outside = (x < 0) | (y < 0) | (x >= W) | (y >= H)
    rgb[outside] = 0
    disc &= ~outside
    return rgb, (disc * 255).astype(np.uint8)


def write_disc_clip(folder, frames=6, variant="full"):
    """Project layout (full frames + mask-bbox box files), or public-code crops ("crop", "scaled")."""
    folder.mkdir(parents=True, exist_ok=True)
    for t in range(frames):
        cx, cy = _centre(t)
        if variant == "full":
            to_full, size = (0.0, 0.0, 1.0, 1.0), (W, H)
        else:  # a square crop around the disc, as the public code stores them
            x0, y0, side = int(cx - 1.5 * RADIUS), int(cy - 1.5 * RADIUS), int(3 * RADIUS)
            if variant == "crop":
                to_full, size = (x0, y0, 1.0, 1.0), (side, side)
            else:  # "scaled": the crop resized to twice its size
                to_full, size = (x0, y0, 0.5, 0.5), (2 * side, 2 * side)
        rgb, mask = _render(t, to_full, size)
        Image.fromarray(rgb).save(folder / f"{t:07d}_rgb.png")
        Image.fromarray(mask).save(folder / f"{t:07d}_mask.png")
        if variant == "full":
            ys, xs = np.nonzero(mask >= 128)
            box = (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
        else:
            box = (x0, y0, side, side)
        (folder / f"{t:07d}_box.txt").write_text(f"{t} {box[0]} {box[1]} {box[2]} {box[3]} {W} {H} 12.5\n")
    return folder


def _centroid_uv(mask):
    v, u = np.nonzero(mask > 0.5)
    return np.array([u.mean() + 0.5, v.mean() + 0.5])


# --------------------------------------------------------------------------- DAVIS


@pytest.fixture(scope="module")
def horsejump():
    folder = shared_data_dir() / "davis" / "horsejump-high"
    if not folder.is_dir():
        pytest.skip(f"real data not found at {folder}")
    return load_sequence(folder, ClipDataConfig())


def test_davis_loads_all_frames(horsejump):
    assert horsejump.layout == "davis" and len(horsejump) == 50
    assert horsejump.indices == list(range(50))
    assert all(f.full_size == (854, 480) for f in horsejump.files)
    assert not horsejump.skipped and not horsejump.missing


@pytest.mark.parametrize("position", [0, 25, 49])
def test_davis_crop_holds_whole_mask(horsejump, position):
    R = horsejump.config.resolution
    frame = horsejump.frame(position)
    assert frame.image.shape == (R, R, 3) and frame.image.dtype == np.float32
    assert frame.mask.shape == frame.dt.shape == (R, R)
    assert 0.0 <= frame.image.min() and frame.image.max() <= 1.0
    assert set(np.unique(frame.mask)) <= {0.0, 1.0}
    full = np.asarray(Image.open(horsejump.files[position].mask)) >= 128
    side = frame.crop_box[2]
    expected = full.sum() * (R / side) ** 2
    assert abs(frame.mask.sum() - expected) < 0.1 * expected
    # margin 0.2: the mask stays off every border of the crop
    assert not (frame.mask[0].any() or frame.mask[-1].any() or frame.mask[:, 0].any() or frame.mask[:, -1].any())
    # the crop's mask centroid maps back onto the full-frame centroid
    ys, xs = np.nonzero(full)
    true_centroid = np.array([xs.mean() + 0.5, ys.mean() + 0.5])
    assert np.abs(frame.to_full(_centroid_uv(frame.mask)) - true_centroid).max() < 2.0
    assert np.allclose(crop_to_full(_centroid_uv(frame.mask), frame.crop_box, R), frame.to_full(_centroid_uv(frame.mask)))


def test_davis_dt_is_distance_to_foreground(horsejump):
    frame = horsejump.frame(10)
    R = frame.resolution
    assert np.all(frame.dt[frame.mask == 1] == 0) and np.all(frame.dt[frame.mask == 0] > 0)
    fg = np.argwhere(frame.mask == 1)
    rng = np.random.default_rng(0)
    for v, u in np.argwhere(frame.mask == 0)[rng.choice(int((frame.mask == 0).sum()), 5, replace=False)]:
        brute = np.sqrt(((fg - (v, u)) ** 2).sum(1)).min() / R
        assert frame.dt[v, u] == pytest.approx(brute, abs=1e-6)


def test_davis_clips_and_dataset(horsejump):
    clips = horsejump.clips(ClipDataConfig(clip_length=10, stride=1, clip_step=10))
    assert clips == [list(range(s, s + 10)) for s in range(0, 50, 10)]
    assert len(horsejump.clips(ClipDataConfig(clip_length=10, stride=2, clip_step=5))) == 7  # starts 0, 5, ..., 30
    cfg = ClipDataConfig(resolution=64, clip_length=10)
    dataset = ClipDataset([horsejump.folder], cfg)
    assert len(dataset) == 5
    item = dataset[1]
    assert item["images"].shape == (10, 3, 64, 64) and item["images"].dtype == torch.float32
    assert item["masks"].shape == item["dts"].shape == (10, 1, 64, 64)
    assert item["crop_boxes"].shape == (10, 3) and item["full_sizes"].shape == (10, 2)
    assert item["frame_indices"].tolist() == list(range(10, 20))
    assert item["full_sizes"][0].tolist() == [854, 480]
    assert item["sequence"] == "horsejump-high" and not bool(item["flipped"])


# --------------------------------------------------------------------------- synthetic layouts


def test_dt_hand_computed(tmp_path):
    """A 50 px square in a 200 px frame; margin 0.5 and R = 100 make the crop 1:1 with the frame."""
    mask = np.zeros((200, 200), np.uint8)
    mask[75:125, 75:125] = 255
    Image.fromarray(mask).save(tmp_path / "0000000_mask.png")
    Image.fromarray(np.full((200, 200, 3), 128, np.uint8)).save(tmp_path / "0000000_rgb.png")
    frame = load_sequence(tmp_path, ClipDataConfig(resolution=100, margin=0.5)).frame(0)
    assert np.allclose(frame.crop_box, [50.0, 50.0, 100.0])
    assert frame.mask.sum() == 2500 and frame.mask[25:75, 25:75].all()
    for k in range(1, 6):  # k pixels left of the square's left column
        assert frame.dt[50, 25 - k] == pytest.approx(k / 100)
    assert frame.dt[20, 20] == pytest.approx(math.sqrt(50) / 100)
    assert frame.dt[50, 50] == 0
    for k in range(5):  # k pixels right of the square's left column: k + 1 from the background column 24
        assert frame.dt_inside[50, 25 + k] == pytest.approx((k + 1) / 100)
    assert frame.dt_inside[50, 50] == pytest.approx(25 / 100)  # columns 25..74: column 75 is 25 away
    assert frame.dt_inside[20, 20] == 0 and frame.flipped().dt_inside[50, 74 - 2] == pytest.approx(3 / 100)
    assert np.allclose(frame.image, srgb8_to_linear(np.array([128, 128, 128])), atol=1e-6)


@pytest.mark.parametrize("variant", ["full", "crop", "scaled"])
def test_synthetic_layouts_map_back_to_the_disc(tmp_path, variant):
    folder = write_disc_clip(tmp_path / variant, frames=4, variant=variant)
    cfg = ClipDataConfig(resolution=64, margin=0.25, clip_length=2)
    seq = load_sequence(folder, cfg)
    assert seq.layout == "frames" and len(seq) == 4
    for i in range(4):
        cx, cy = _centre(i)
        frame = seq.frame(i)
        assert frame.full_size == (W, H) and frame.index == i
        x0, y0, side = frame.crop_box
        assert np.allclose(seq.crop_box(i), frame.crop_box)
        assert abs(x0 + side / 2 - cx) < 1.0 and abs(y0 + side / 2 - cy) < 1.0
        assert abs(side / (1 + 2 * cfg.margin) / 2 - RADIUS) < 1.0
        assert np.abs(frame.to_full(_centroid_uv(frame.mask)) - (cx, cy)).max() < 1.0
        radius = math.sqrt(frame.mask.sum() * (side / 64) ** 2 / math.pi)
        assert abs(radius - RADIUS) < 1.0
        centre_uv = full_to_crop([cx - 4.0, cy + 4.0], frame.crop_box, 64)  # inside the disc, off the marker
        u, v = (int(c) for c in centre_uv)
        assert np.allclose(frame.image[v, u], srgb8_to_linear(np.array(DISC_RGB)), atol=1e-4)
    assert seq.files[0].box is not None and seq.files[0].sharpness == 12.5


def test_layout_variants_agree(tmp_path):
    cfg = ClipDataConfig(resolution=48)
    boxes = [load_sequence(write_disc_clip(tmp_path / v, frames=3, variant=v), cfg).crop_box(2) for v in ("full", "crop", "scaled")]
    assert np.abs(boxes[0] - boxes[1]).max() < 1.0 and np.abs(boxes[0] - boxes[2]).max() < 1.0


def test_crop_extending_past_the_frame_is_padded(tmp_path):
    mask = np.zeros((60, 80), np.uint8)
    mask[0:20, 0:10] = 255  # in the top-left corner: the square crop extends past two edges
    Image.fromarray(mask).save(tmp_path / "0000000_mask.png")
    Image.fromarray(np.full((60, 80, 3), 255, np.uint8)).save(tmp_path / "0000000_rgb.png")
    frame = load_sequence(tmp_path, ClipDataConfig(resolution=40, margin=0.5)).frame(0)
    x0, y0, side = frame.crop_box
    assert x0 < 0 and y0 < 0 and side == pytest.approx(40.0)
    assert frame.image[0, 0].max() == 0 and frame.image[20, 20].min() == pytest.approx(1.0)
    assert frame.mask.sum() == 200


def test_round_trip_helpers():
    rng = np.random.default_rng(1)
    uv = rng.uniform(0, 64, (10, 2))
    box = np.array([-12.5, 30.0, 210.0])
    for flipped in (False, True):
        assert np.allclose(full_to_crop(crop_to_full(uv, box, 64, flipped), box, 64, flipped), uv)
    assert np.allclose(crop_to_full([[0.0, 0.0], [64.0, 64.0]], box, 64), [[-12.5, 30.0], [197.5, 240.0]])


def test_flip(tmp_path):
    seq = load_sequence(write_disc_clip(tmp_path / "clip", frames=2), ClipDataConfig(resolution=64))
    frame = seq.frame(1)
    flipped = frame.flipped()
    assert flipped.is_flipped and not frame.is_flipped
    assert np.array_equal(flipped.image, np.flip(frame.image, axis=1))
    assert np.array_equal(flipped.mask, np.flip(frame.mask, axis=1))
    assert np.array_equal(flipped.dt, np.flip(frame.dt, axis=1))
    assert np.array_equal(flipped.crop_box, frame.crop_box)
    assert np.array_equal(flipped.flipped().image, frame.image) and not flipped.flipped().is_flipped
    # a point of the flipped crop maps back to the mirror (about the crop's centre line) of the same point unflipped
    uv = np.array([10.25, 40.5])
    x0, _, side = frame.crop_box
    plain, mirrored = frame.to_full(uv), flipped.to_full(uv)
    assert mirrored == pytest.approx([2 * (x0 + side / 2) - plain[0], plain[1]])
    # the green marker (right of the disc centre) is found left in the flipped crop, and maps back onto itself
    green = (flipped.image[..., 1] > 0.5) & (flipped.image[..., 0] < 0.1)
    v, u = np.nonzero(green)
    assert u.mean() < 32
    assert np.abs(flipped.to_full([u.mean() + 0.5, v.mean() + 0.5]) - _mark(1)).max() < 1.0


def test_dataset_flip_is_deterministic_per_clip(tmp_path):
    folder = write_disc_clip(tmp_path / "clip", frames=8)
    base = ClipDataConfig(resolution=32, clip_length=2, seed=5)
    plain = ClipDataset(folder, base)
    always = ClipDataset(folder, ClipDataConfig(resolution=32, clip_length=2, seed=5, flip=1.0))
    half = ClipDataset(folder, ClipDataConfig(resolution=32, clip_length=2, seed=5, flip=0.5))
    assert len(plain) == 4
    assert torch.equal(always[2]["images"], torch.flip(plain[2]["images"], dims=[-1]))
    assert bool(always[2]["flipped"]) and not bool(plain[2]["flipped"])
    flags = [bool(half[i]["flipped"]) for i in range(len(half))]
    assert flags == [bool(half[i]["flipped"]) for i in range(len(half))]
    for i, flag in enumerate(flags):
        g = torch.Generator().manual_seed(5 + i)
        assert flag == bool(torch.rand((), generator=g) < 0.5)


def test_sequence_folders(tmp_path):
    write_disc_clip(tmp_path / "a", frames=2)
    write_disc_clip(tmp_path / "b", frames=2)
    (tmp_path / "notes").mkdir()
    assert sequence_folders(tmp_path) == [tmp_path / "a", tmp_path / "b"]
    assert sequence_folders(tmp_path / "a") == [tmp_path / "a"]


# --------------------------------------------------------------------------- bad input


def _break(folder, kind):
    """Damage frame 3; returns the file the error must name and a fragment of the problem."""
    rgb, mask, box = (folder / f"0000003_{s}" for s in ("rgb.png", "mask.png", "box.txt"))
    if kind == "no_mask":
        mask.unlink()
        return rgb, "no mask"
    if kind == "garbage_rgb":
        rgb.write_bytes(b"this is not a PNG file " * 50)
        return rgb, "cannot decode image"
    if kind == "truncated_rgb":
        data = rgb.read_bytes()
        rgb.write_bytes(data[: len(data) // 2])
        return rgb, "cannot decode image"
    if kind == "empty_mask":
        Image.fromarray(np.zeros((H, W), np.uint8)).save(mask)
        return mask, "empty mask"
    if kind == "mask_size":
        Image.open(mask).resize((W - 8, H)).save(mask)
        return mask, "mask is 152x120"
    if kind == "box_text":
        box.write_text("3 10 20 abc 40 160 120 1.0\n")
        return box, "malformed box file"
    if kind == "box_count":
        box.write_text("3 10 20 30\n")
        return box, "malformed box file"
    if kind == "box_size":
        box.write_text("3 10 20 0 40 160 120 1.0\n")
        return box, "malformed box file"
    if kind == "rgb_size":
        Image.fromarray(np.zeros((H // 2, W // 2, 3), np.uint8)).save(rgb)
        Image.fromarray(np.full((H // 2, W // 2), 255, np.uint8)).save(mask)
        return rgb, "neither the full frame"
    raise AssertionError(kind)


BAD = ["no_mask", "garbage_rgb", "truncated_rgb", "empty_mask", "mask_size", "box_text", "box_count", "box_size", "rgb_size"]


@pytest.mark.parametrize("kind", BAD)
def test_bad_frame_raises_naming_the_file(tmp_path, kind):
    folder = write_disc_clip(tmp_path / "clip", frames=6)
    path, problem = _break(folder, kind)
    with pytest.raises(InputError, match=problem) as info:
        load_sequence(folder, ClipDataConfig(clip_length=2))
    assert str(info.value).startswith(str(path)) and info.value.path == str(path)


@pytest.mark.parametrize("kind", BAD)
def test_skip_bad_warns_and_drops_the_clip(tmp_path, kind):
    folder = write_disc_clip(tmp_path / "clip", frames=6)
    path, problem = _break(folder, kind)
    cfg = ClipDataConfig(resolution=32, clip_length=2, skip_bad=True)
    with pytest.warns(SkippedFrameWarning, match=problem) as record:
        seq = load_sequence(folder, cfg)
    assert any(path.name in str(w.message) for w in record)
    assert seq.indices == [0, 1, 2, 4, 5] and seq.skipped[0][0] == path
    assert [[seq.indices[p] for p in clip] for clip in seq.clips()] == [[0, 1], [4, 5]]
    with pytest.warns(SkippedFrameWarning, match=problem):
        assert len(ClipDataset(folder, cfg)) == 2


def test_truncated_rgb_without_verify_raises_on_decode(tmp_path):
    folder = write_disc_clip(tmp_path / "clip", frames=4)
    path, _ = _break(folder, "truncated_rgb")
    seq = load_sequence(folder, ClipDataConfig(verify=False))
    seq.frame(2)
    with pytest.raises(InputError, match="cannot decode image") as info:
        seq.frame(3)
    assert info.value.path == str(path)


def test_missing_frames_are_reported_and_not_spanned(tmp_path):
    folder = write_disc_clip(tmp_path / "clip", frames=6)
    for suffix in ("rgb.png", "mask.png", "box.txt"):
        (folder / f"0000003_{suffix}").unlink()
    with pytest.warns(UserWarning, match="1 missing frames"):
        seq = load_sequence(folder, ClipDataConfig(clip_length=2))
    assert seq.missing == [3]
    assert [[seq.indices[p] for p in clip] for clip in seq.clips()] == [[0, 1], [4, 5]]


def test_mask_without_rgb(tmp_path):
    folder = write_disc_clip(tmp_path / "clip", frames=3)
    (folder / "0000001_rgb.png").unlink()
    with pytest.raises(InputError, match="mask without an rgb") as info:
        load_sequence(folder)
    assert info.value.path == str(folder / "0000001_mask.png")


def test_bad_folders(tmp_path):
    with pytest.raises(InputError, match="no such folder"):
        load_sequence(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no frames found") as info:
        load_sequence(tmp_path / "empty")
    assert info.value.path == str(tmp_path / "empty")
    folder = write_disc_clip(tmp_path / "clip", frames=2)
    for t in range(2):
        Image.fromarray(np.zeros((H, W), np.uint8)).save(folder / f"{t:07d}_mask.png")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SkippedFrameWarning)
        with pytest.raises(InputError, match="no usable frame") as info:
            load_sequence(folder, ClipDataConfig(skip_bad=True))
    assert info.value.path == str(folder)


def test_too_short_for_a_clip(tmp_path):
    folder = write_disc_clip(tmp_path / "clip", frames=3)
    with pytest.raises(InputError, match="no complete clip of 10 frames"):
        ClipDataset(folder, ClipDataConfig())


def test_davis_palette_masks(tmp_path):
    (tmp_path / "JPEGImages").mkdir()
    (tmp_path / "Annotations").mkdir()
    for t in range(3):
        rgb, mask = _render(t, (0.0, 0.0, 1.0, 1.0), (W, H))
        Image.fromarray(rgb).save(tmp_path / "JPEGImages" / f"{t:05d}.jpg", quality=95)
        palette = Image.fromarray((mask > 0).astype(np.uint8), mode="P")
        palette.putpalette([0, 0, 0, 128, 0, 0] + [0] * 762)
        palette.save(tmp_path / "Annotations" / f"{t:05d}.png")
    seq = load_sequence(tmp_path, ClipDataConfig(resolution=48))
    assert seq.layout == "davis" and len(seq) == 3
    frame = seq.frame(2)
    assert np.abs(frame.to_full(_centroid_uv(frame.mask)) - _centre(2)).max() < 1.0


def test_config_validation():
    with pytest.raises(InputError, match="resolution"):
        ClipDataConfig(resolution=0)
    with pytest.raises(InputError, match="flip"):
        ClipDataConfig(flip=1.5)
    with pytest.raises(InputError, match="clip_step"):
        ClipDataConfig(clip_step=0)
    assert ClipDataConfig(clip_length=7).start_step == 7 and ClipDataConfig(clip_step=3).start_step == 3
