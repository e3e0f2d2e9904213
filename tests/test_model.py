"""Networks of the per-frame model: shapes, conventions, bone-feature sampling, the DINO loader."""

import math

import numpy as np
import pytest
import torch

from ponymitsuba.errors import InputError
from ponymitsuba.model.articulation import (
    ArticulationConfig,
    ArticulationNetwork,
    BoneFeatures,
    bone_position_inputs,
    project_to_pixels,
    sample_feature_map,
)
from ponymitsuba.model.deformation import DeformationConfig, ShapeDeformation
from ponymitsuba.model.encoder import (
    ConvEncoder,
    DinoEncoder,
    EncoderConfig,
    VisionTransformer,
    build_encoder,
    load_vit_weights,
)
from ponymitsuba.model.encoding import harmonic_encoding
from ponymitsuba.model.heads import (
    AlbedoConfig,
    AlbedoHead,
    LightHead,
    ViewpointConfig,
    ViewpointHead,
    viewpoint_rotation,
)
from ponymitsuba.model.per_frame import nominal_depth, select_hypothesis


def test_harmonic_encoding_layout():
    x = torch.tensor([[0.5, -1.0]])
    code = harmonic_encoding(x, 2)
    # sines of (x1 f0, x1 f1, x2 f0, x2 f1), then cosines; frequencies 1, 2
    angles = torch.tensor([0.5, 1.0, -1.0, -2.0])
    assert torch.allclose(code[0], torch.cat([angles.sin(), angles.cos()]))
    assert harmonic_encoding(x, 8, include_input=True).shape == (1, 2 * 17)


# --------------------------------------------------------------------------- bone features


def _feature_map():
    """[1, 2, 4, 4]: channel 0 = row^2 + 3 col (not bilinear, so interpolation is tested), channel 1 = 7."""
    rows, cols = torch.meshgrid(torch.arange(4.0), torch.arange(4.0), indexing="ij")
    return torch.stack([rows ** 2 + 3 * cols, torch.full((4, 4), 7.0)])[None]


def test_sample_feature_map_matches_a_hand_bilinear_sample():
    fmap = _feature_map()  # covers an 8 x 8 image: each cell is 2 x 2 pixels, centred at odd pixel coordinates
    uv = torch.tensor([[[3.0, 5.0], [2.5, 1.5], [-4.0, 100.0]]])
    samples = sample_feature_map(fmap, uv, width=8, height=8)
    assert samples.shape == (1, 3, 2)
    # (3, 5) -> column 3 * 4 / 8 - 0.5 = 1, row 5 * 4 / 8 - 0.5 = 2: exactly cell (2, 1) = 4 + 3
    assert samples[0, 0, 0].item() == pytest.approx(7.0)
    # (2.5, 1.5) -> column 0.75, row 0.25: rows 0 and 1 weigh 0.75 / 0.25 -> 0.25 * 1 + 3 * 0.75
    assert samples[0, 1, 0].item() == pytest.approx(0.25 + 2.25)
    # far outside: the border cell (3, 0)
    assert samples[0, 2, 0].item() == pytest.approx(9.0)
    assert torch.allclose(samples[..., 1], torch.full((1, 3), 7.0))


def test_bone_features_sample_at_the_projected_midpoint():
    config = ArticulationConfig(harmonics=8, pe_dim=16)
    focal, size = 10.0, 8
    features = BoneFeatures(feature_dim=2, global_dim=3, config=config, image_size=size, focal_px=focal, centre_cam=[0.0, 0.0, 5.0])
    # one bone whose midpoint (x, y, z) = (-0.5, 0.5, 5) projects to u = 10 * -0.1 + 4 = 3, v = 10 * 0.1 + 4 = 5
    heads = torch.tensor([-0.5, 0.0, 5.0]).view(1, 1, 1, 3)
    tails = torch.tensor([-0.5, 1.0, 5.0]).view(1, 1, 1, 3)
    glob = torch.tensor([[1.0, 2.0, 3.0]])
    out = features(_feature_map(), glob, heads, tails)
    assert out.shape == (1, 1, 1, 2 + 3 + 16) and features.out_dim == 21
    assert out[0, 0, 0, 0].item() == pytest.approx(7.0)  # cell (2, 1) as in the hand sample above
    assert torch.equal(out[0, 0, 0, 2:5], glob[0])


def test_bone_position_inputs_are_the_nine_numbers():
    heads = torch.tensor([[[0.0, 0.0, 6.0], [1.0, 0.0, 6.0]]])
    tails = heads + torch.tensor([0.0, 1.0, 0.0])
    mid_uv = project_to_pixels(0.5 * (heads + tails), 100.0, 64, 64)
    numbers = bone_position_inputs(heads, tails, mid_uv, 64, torch.tensor([0.0, 0.0, 6.0]))
    assert numbers.shape == (1, 2, 9)
    assert torch.allclose(numbers[0, 0], torch.tensor([0.0, (100 * 0.5 / 6) / 32, 0, 0, 0, 0, 1, 0, -1.0]))
    assert numbers[0, 1, -1].item() == 1.0  # bone index mapped to [-1, 1]


def test_full_preset_bone_features_are_640_wide():
    from ponymitsuba.train.stage1 import full_preset

    cfg = full_preset()
    features = BoneFeatures(cfg.model.encoder.feature_dim, cfg.model.encoder.global_dim, cfg.model.articulation, 256, 500.0, [0, 0, 6])
    assert features.out_dim == 640


def test_articulation_network_respects_the_constraint_map():
    net = ArticulationNetwork(12, ArticulationConfig(hidden=16, layers=2))
    with torch.no_grad():
        net.mlp[-1].weight.normal_(0, 100.0)  # saturate the tanh
    angles, raw = net(torch.randn(3, 2, 20, 12))
    assert angles.shape == raw.shape == (3, 2, 20, 3)
    limit = torch.full((20, 3), math.radians(60.0))
    limit[8:, 1:] *= 0.3  # legs: side and twist
    assert (angles.abs() <= limit + 1e-6).all()
    assert (angles.abs() > 0.9 * limit).float().mean() > 0.5


# --------------------------------------------------------------------------- heads


def test_viewpoint_head_shapes_and_sectors():
    cfg = ViewpointConfig(hypotheses=4, hidden=16, sector_overlap=1.0)
    head = ViewpointHead(8, cfg, camera_distance=10.0, nominal_depth=6.0)
    with torch.no_grad():
        head.mlp[-1].weight.normal_(0, 10.0)
    view = head(torch.randn(5, 8))
    assert view.predicted_loss.shape == (5, 4) and view.rotation.shape == (5, 4, 3, 3) and view.translation.shape == (5, 4, 3)
    eye = torch.eye(3).expand(5, 4, 3, 3)
    assert torch.allclose(view.rotation @ view.rotation.transpose(-1, -2), eye, atol=1e-5)
    assert torch.allclose(torch.linalg.det(view.rotation), torch.ones(5, 4), atol=1e-5)
    for k in range(4):  # hypothesis k stays in the sector [90 k, 90 (k + 1)] degrees
        azimuth = torch.rad2deg(view.azimuth[:, k])
        assert (azimuth >= 90 * k - 1e-4).all() and (azimuth <= 90 * (k + 1) + 1e-4).all()
    depth = 10.0 - view.translation[..., 2]
    assert (depth >= 6.0 * 0.75 - 1e-5).all() and (depth <= 6.0 * 1.25 + 1e-5).all()


def test_viewpoint_head_starts_at_the_sector_centres():
    head = ViewpointHead(8, ViewpointConfig(hypotheses=4, hidden=16), camera_distance=10.0, nominal_depth=6.0)
    view = head(torch.randn(2, 8))
    assert torch.allclose(torch.rad2deg(view.azimuth), torch.tensor([45.0, 135.0, 225.0, 315.0]).expand(2, 4), atol=1.0)


def test_viewpoint_rotation_matches_an_orbit_camera():
    """Rotating the animal by R in front of the fixed camera = a camera on the orbit at (azimuth, elevation)."""
    from ponymitsuba.scenes.camera import Camera

    points = np.random.default_rng(0).uniform(-1, 1, (20, 3))
    fixed = Camera()
    for azimuth, elevation in [(0.0, 0.0), (90.0, 0.0), (30.0, 20.0), (200.0, 35.0)]:
        rotation = viewpoint_rotation(torch.tensor(math.radians(azimuth)), torch.tensor(math.radians(elevation)), torch.tensor(0.0)).double().numpy()
        seen = fixed.project(points @ rotation.T)
        expected = Camera.orbit(azimuth, elevation).project(points)
        assert np.allclose(seen, expected, atol=1e-6), (azimuth, elevation)


def test_light_head_ranges():
    head = LightHead(8, hidden=16)
    with torch.no_grad():
        head.mlp[-1].weight.normal_(0, 50.0)
    light = head(torch.randn(64, 8))
    assert light.direction.shape == (64, 3) and light.ambient.shape == light.diffuse.shape == (64,)
    assert torch.allclose(light.direction.norm(dim=-1), torch.ones(64), atol=1e-5)
    assert (light.ambient >= 0).all() and (light.ambient <= 1).all()
    assert (light.diffuse >= 0.5).all() and (light.diffuse <= 1).all()
    assert light.ambient.min() < 0.1 and light.ambient.max() > 0.9  # the whole range is reachable


@pytest.mark.parametrize("mode", ["uniform", "field"])
def test_albedo_head_shapes(mode):
    head = AlbedoHead(8, AlbedoConfig(mode=mode, hidden=16, harmonics=3))
    albedo = head(torch.randn(4, 8), torch.rand(30, 3))
    assert albedo.shape == (4, 30, 3)
    assert (albedo > 0).all() and (albedo < 1).all()
    if mode == "uniform":
        assert torch.allclose(albedo, albedo[:, :1].expand(-1, 30, -1))
    with pytest.raises(InputError):
        AlbedoHead(8, AlbedoConfig(mode="texture"))


# --------------------------------------------------------------------------- deformation


def test_deformation_starts_at_zero_and_is_symmetric():
    field = ShapeDeformation(8, DeformationConfig(hidden=16, layers=3, harmonics=3, condition_dim=4, max_offset=0.2))
    points = torch.rand(50, 3) * 2 - 1
    clip_features = torch.randn(2, 8)
    assert torch.count_nonzero(field(points, clip_features)) == 0
    with torch.no_grad():
        field.mlp[-1].weight.normal_(0, 1.0)
    offsets = field(points, clip_features)
    assert offsets.shape == (2, 50, 3) and offsets.abs().max() <= 0.2
    mirrored = points * torch.tensor([-1.0, 1.0, 1.0])
    mirrored_offsets = field(mirrored, clip_features)
    assert torch.allclose(mirrored_offsets, offsets * torch.tensor([-1.0, 1.0, 1.0]), atol=1e-6)
    assert not torch.allclose(offsets[0], offsets[1])  # conditioned on the clip


# --------------------------------------------------------------------------- encoders


def test_conv_encoder_shapes():
    encoder = build_encoder(EncoderConfig(kind="conv", feature_dim=12, global_dim=20, conv_channels=[8, 8, 16, 16]), 64)
    assert isinstance(encoder, ConvEncoder)
    out = encoder(torch.rand(3, 3, 64, 64))
    assert out.feature_map.shape == (3, 12, 8, 8) and out.global_feature.shape == (3, 20)


def test_conv_encoder_with_the_mask_channel():
    encoder = build_encoder(EncoderConfig(kind="conv", input="image+mask", feature_dim=4, global_dim=6, conv_channels=[4, 4, 4]), 32)
    images, masks = torch.rand(2, 3, 32, 32), torch.zeros(2, 1, 32, 32)
    first = encoder(images, masks).global_feature
    masks[:, :, 8:24, 8:24] = 1.0
    assert not torch.allclose(first, encoder(images, masks).global_feature)  # the mask is seen
    with pytest.raises(InputError, match="masks"):
        encoder(images)
    with pytest.raises(InputError, match="image"):
        build_encoder(EncoderConfig(kind="dino_vit", input="image+mask", vit_dims=[32, 1, 2], vit_base_size=32), 32)


TINY = [32, 2, 2]  # embed_dim, depth, heads


def _tiny_config(path=None, **kwargs) -> EncoderConfig:
    return EncoderConfig(kind="dino_vit", vit_dims=TINY, patch_size=8, vit_base_size=32, feature_dim=6, global_dim=5, weights=None if path is None else str(path), **kwargs)


def test_vit_parameter_names_follow_dino():
    names = set(VisionTransformer(8, 32, 2, 2, base_size=32).state_dict())
    for key in ["patch_embed.proj.weight", "cls_token", "pos_embed", "blocks.1.norm1.weight", "blocks.1.attn.qkv.weight", "blocks.1.attn.qkv.bias",
                "blocks.1.attn.proj.weight", "blocks.1.norm2.bias", "blocks.1.mlp.fc1.weight", "blocks.1.mlp.fc2.bias", "norm.weight"]:
        assert key in names
    assert VisionTransformer(8, 384, 1, 6).state_dict()["pos_embed"].shape == (1, 785, 384)  # ViT-S/8 at 224 px


def test_dino_checkpoint_loads_and_predicts(tmp_path):
    torch.manual_seed(0)
    source = VisionTransformer(8, *TINY, base_size=32)
    path = tmp_path / "tiny_dino.pth"
    torch.save(source.state_dict(), path)
    encoder = build_encoder(_tiny_config(path), 64)
    assert isinstance(encoder, DinoEncoder)
    for key, value in source.state_dict().items():
        assert torch.equal(encoder.vit.state_dict()[key], value), key
    out = encoder(torch.rand(2, 3, 64, 64))  # 64 px: an 8 x 8 patch grid, the 4 x 4 positional grid interpolated
    assert out.feature_map.shape == (2, 6, 8, 8) and out.global_feature.shape == (2, 5)
    assert all(not p.requires_grad for p in encoder.vit.parameters())  # frozen by default
    assert any(p.requires_grad for p in encoder.to_feature_map.parameters())


def test_dino_training_checkpoint_layout_and_head_keys_load(tmp_path):
    source = VisionTransformer(8, *TINY, base_size=32)
    state = {f"module.backbone.{k}": v for k, v in source.state_dict().items()}
    state["module.head.mlp.0.weight"] = torch.zeros(3, 3)  # DINO's projection head: not part of the features
    path = tmp_path / "checkpoint.pth"
    torch.save({"teacher": state, "epoch": 3}, path)
    vit = VisionTransformer(8, *TINY, base_size=32)
    load_vit_weights(vit, path)
    assert torch.equal(vit.pos_embed, source.pos_embed)


def test_positional_embedding_interpolation():
    vit = VisionTransformer(8, *TINY, base_size=32)
    assert vit.interpolated_pos_embed(4, 4) is vit.pos_embed
    resized = vit.interpolated_pos_embed(6, 10)
    assert resized.shape == (1, 1 + 60, 32)
    assert torch.equal(resized[:, 0], vit.pos_embed[:, 0])  # the class token's embedding is kept


def test_mismatching_checkpoint_names_the_file_and_keys(tmp_path):
    state = VisionTransformer(8, *TINY, base_size=32).state_dict()
    del state["blocks.1.mlp.fc2.bias"]
    state["blocks.5.attn.qkv.weight"] = torch.zeros(3, 3)
    state["norm.weight"] = torch.ones(64)
    path = tmp_path / "wrong.pth"
    torch.save(state, path)
    with pytest.raises(InputError) as err:
        build_encoder(_tiny_config(path), 64)
    message = str(err.value)
    assert str(path) in message
    assert "missing keys: blocks.1.mlp.fc2.bias" in message
    assert "unexpected keys: blocks.5.attn.qkv.weight" in message
    assert "norm.weight (file (64,), model (32,))" in message


def test_missing_or_unreadable_weights_file(tmp_path):
    with pytest.raises(InputError, match="not found") as err:
        build_encoder(_tiny_config(tmp_path / "absent.pth"), 64)
    assert "absent.pth" in str(err.value)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="garbage.pth"):
        build_encoder(_tiny_config(garbage), 64)


def test_random_vit_without_weights_and_trainable_option():
    encoder = build_encoder(_tiny_config(freeze=False), 32)
    out = encoder(torch.rand(1, 3, 32, 32))
    out.global_feature.sum().backward()
    assert encoder.vit.patch_embed.proj.weight.grad is not None


# --------------------------------------------------------------------------- assembled model


def test_nominal_depth_fills_the_crop():
    depth = nominal_depth(25.0, 0.2)
    visible = 2 * depth * math.tan(math.radians(12.5))
    assert visible == pytest.approx(2.0 * 1.4)


def test_select_hypothesis():
    values = torch.arange(24.0).view(3, 4, 2)
    picked = select_hypothesis(values, torch.tensor([0, 3, 1]))
    assert torch.equal(picked, torch.stack([values[0, 0], values[1, 3], values[2, 1]]))


@pytest.fixture(scope="module")
def instance():
    from ponymitsuba.instance import builtin_instance

    return builtin_instance(0, skinning="public")


def test_posed_vertices_match_rig_pose(instance):
    """The model's blended skinning equals `rig.skinning.pose` (LBS then the root pose)."""
    from ponymitsuba.model.per_frame import PerFrameModel, PerFrameModelConfig
    from ponymitsuba.rig.skinning import forward_kinematics, pose

    model = PerFrameModel(PerFrameModelConfig(encoder=EncoderConfig(feature_dim=4, global_dim=8, conv_channels=[4, 4, 4, 4])), 32, instance)
    torch.manual_seed(0)
    frames, hypotheses = 3, 2
    rest = model.rest_vertices + 0.05 * torch.randn(frames, 1, 3)
    joints = model.rest_joints + 0.05 * torch.randn(frames, 1, 3)
    angles = 0.3 * torch.randn(frames, hypotheses, 20, 3)
    rotation = viewpoint_rotation(torch.rand(frames, hypotheses), torch.rand(frames, hypotheses), torch.rand(frames, hypotheses))
    translation = torch.randn(frames, hypotheses, 3)
    out = {"bone_transforms": forward_kinematics(joints[:, None], instance.skeleton, angles)[..., :3, :], "rotation": rotation,
           "translation": translation, "rest_vertices": rest}
    expected = pose(rest[:, None], instance.skeleton, angles, rotation, translation, weights=model.skin_weights, joints=joints[:, None], root_format="matrix")
    assert torch.allclose(model.posed_vertices(out), expected, atol=1e-5)


def test_per_frame_model_output_shapes(instance):
    from ponymitsuba.model.per_frame import PerFrameModel, PerFrameModelConfig

    cfg = PerFrameModelConfig(encoder=EncoderConfig(feature_dim=8, global_dim=16, conv_channels=[8, 8, 8, 8]), viewpoint=ViewpointConfig(hypotheses=3, hidden=16),
                              articulation=ArticulationConfig(pe_dim=8, hidden=16), deformation=DeformationConfig(hidden=16, condition_dim=8), albedo=AlbedoConfig(hidden=8))
    model = PerFrameModel(cfg, 64, instance)
    out = model(torch.rand(2, 3, 3, 64, 64))
    V, B = instance.rest_vertices.shape[0], instance.skeleton.num_bones
    shapes = {
        "predicted_loss": (6, 3), "rotation": (6, 3, 3, 3), "translation": (6, 3, 3), "angles": (6, 3, B, 3), "bone_transforms": (6, 3, B, 3, 4),
        "rest_vertices": (6, V, 3), "offsets": (2, V, 3), "light_direction": (6, 3), "ambient": (6,), "diffuse": (6,), "albedo": (6, V, 3),
    }
    for key, shape in shapes.items():
        assert tuple(out[key].shape) == shape, key
    assert torch.equal(out["rest_vertices"][3], out["rest_vertices"][5])  # one shape per clip
    assert model.posed_vertices(out).shape == (6, 3, V, 3)
    chosen = torch.tensor([[2], [0], [1], [1], [0], [2]])
    some = torch.arange(0, V, 7)
    picked = model.posed_vertices(out, chosen, some)
    assert picked.shape == (6, 1, some.numel(), 3)
    assert torch.allclose(picked[:, 0], select_hypothesis(model.posed_vertices(out), chosen[:, 0])[:, some], atol=1e-6)
    assert not any(k in model.state_dict() for k in ("rest_vertices", "faces", "skin_weights"))  # the instance is rebuilt, not saved
