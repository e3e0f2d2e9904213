"""The per-frame reconstruction model (SPEC section 6, stage 1; MagicPony-like, the teacher).

    images [N, K, 3, R, R]
      -> encoder: feature map F_t, global feature g_t                (encoder.py)
      -> H viewpoint hypotheses (root pose, predicted loss), light   (heads.py)
      -> clip shape deformation of the instance's rest mesh          (deformation.py)
      -> bone features under each hypothesis -> articulation         (articulation.py)
      -> bone transforms per hypothesis; `posed_vertices` skins       (rig.skinning)
         the chosen hypotheses (all vertices, or a few for scoring)
      -> albedo per vertex                                           (heads.py)

Rendering is not part of the model (the training stage calls Mitsuba on its
outputs), so the model is a plain torch module that DDP can wrap. The
instance (rest mesh, skeleton, skinning weights) is fixed: it is rebuilt from
`instance` (e.g. "builtin:0") when the model is, and kept out of the state
dict.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn as nn

from ponymitsuba.model.articulation import ArticulationConfig, ArticulationNetwork, BoneFeatures
from ponymitsuba.model.deformation import DeformationConfig, ShapeDeformation
from ponymitsuba.model.encoder import EncoderConfig, build_encoder
from ponymitsuba.model.heads import AlbedoConfig, AlbedoHead, LightHead, ViewpointConfig, ViewpointHead

__all__ = ["PerFrameModel", "PerFrameModelConfig", "nominal_depth", "select_hypothesis"]


@dataclass
class PerFrameModelConfig:
    """The per-frame model: instance, encoder, heads, articulation, deformation."""

    instance: str = "builtin:0"
    """The animal: a mesh path or 'builtin[:SEED]' (`instance.prepare_instance`)."""

    skinning: str = "public"
    """Skinning weights: 'public' (the public code's, as the data sets are rendered) or 'supp'."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    """The image encoder."""

    viewpoint: ViewpointConfig = field(default_factory=ViewpointConfig)
    """Viewpoint hypotheses and root-pose ranges."""

    articulation: ArticulationConfig = field(default_factory=ArticulationConfig)
    """Bone features and the articulation network."""

    deformation: DeformationConfig = field(default_factory=DeformationConfig)
    """The per-clip shape deformation."""

    albedo: AlbedoConfig = field(default_factory=AlbedoConfig)
    """The albedo head."""

    light_hidden: int = 64
    """Hidden width of the light head."""

    crop_margin: float = 0.2
    """The data's crop margin (`ClipDataConfig.margin`): sets the nominal depth of the animal."""


def nominal_depth(fov_deg: float, margin: float, extent: float = 2.0) -> float:
    """Depth at which an object `extent` wide fills a crop of side extent * (1 + 2 margin) (the data's crops)."""
    return extent * (1.0 + 2.0 * margin) / (2.0 * math.tan(math.radians(fov_deg) / 2.0))


def select_hypothesis(tensor: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """[F, H, ...] -> [F, ...]: hypothesis index[f] of frame f (differentiable in tensor)."""
    gather = index.view((-1, 1) + (1,) * (tensor.dim() - 2)).expand((-1, 1) + tensor.shape[2:])
    return tensor.gather(1, gather)[:, 0]


class PerFrameModel(nn.Module):
    """images [N, K, 3, R, R] (and masks, for an 'image+mask' encoder) -> per-frame hypotheses of the posed animal.

    Args:
        config: the model's configuration.
        image_size: R, the crop side in pixels.
        instance: a prepared `Instance` (None: `prepare_instance(config.instance)`).
    """

    def __init__(self, config: PerFrameModelConfig, image_size: int, instance=None):
        super().__init__()
        from ponymitsuba.instance import prepare_instance
        from ponymitsuba.scenes.camera import DEFAULT_DISTANCE, Camera

        self.config, self.image_size = config, int(image_size)
        self.instance = instance if instance is not None else prepare_instance(config.instance, skinning=config.skinning)
        self.skeleton = self.instance.skeleton
        camera = Camera(width=self.image_size, height=self.image_size)
        self.focal_px = float(camera.focal_px)
        depth = nominal_depth(camera.fov_deg, config.crop_margin)
        self.register_buffer("world_to_camera", torch.tensor(camera.world_to_camera, dtype=torch.float32), persistent=False)
        self.register_buffer("rest_vertices", self.instance.rest_vertices.float().clone(), persistent=False)
        self.register_buffer("rest_joints", self.skeleton.joints.float().clone(), persistent=False)
        self.register_buffer("skin_weights", self.instance.weights.float().clone(), persistent=False)
        self.register_buffer("faces", torch.as_tensor(self.instance.mesh.faces, dtype=torch.int64).clone(), persistent=False)

        enc = config.encoder
        self.encoder = build_encoder(enc, self.image_size)
        self.viewpoint = ViewpointHead(enc.global_dim, config.viewpoint, DEFAULT_DISTANCE, depth)
        self.light = LightHead(enc.global_dim, config.light_hidden)
        self.albedo = AlbedoHead(enc.global_dim, config.albedo)
        self.bone_features = BoneFeatures(enc.feature_dim, enc.global_dim, config.articulation, self.image_size, self.focal_px, [0.0, 0.0, depth])
        self.articulation = ArticulationNetwork(self.bone_features.out_dim, config.articulation)
        self.deformation = ShapeDeformation(enc.global_dim, config.deformation) if config.deformation.enabled else None

    @property
    def uses_masks(self) -> bool:
        """Whether the forward takes the frames' masks as input (encoder input 'image+mask')."""
        return self.config.encoder.input == "image+mask"

    @property
    def hypotheses(self) -> int:
        return self.config.viewpoint.hypotheses

    def _to_camera(self, points_world: torch.Tensor) -> torch.Tensor:
        rotation, translation = self.world_to_camera[:3, :3], self.world_to_camera[:3, 3]
        return points_world @ rotation.T + translation

    def posed_vertices(self, out: dict, chosen: torch.Tensor | None = None, vertex_index: torch.Tensor | None = None) -> torch.Tensor:
        """World-space vertices of the hypotheses `chosen` [F, S] (None: all H) of a forward's output -> [F, S, V', 3].

        Linear blend skinning then the root pose, as `rig.skinning.pose`, with the bone transforms blended per
        vertex first (one [V', B] x [B, F S 12] product). `vertex_index` [V'] restricts it to some vertices
        (the viewpoint proxy needs a few hundred). Pure tensor algebra on the forward's outputs and the fixed
        skinning weights: no parameters, so it may run outside the (DDP-wrapped) forward.
        """
        transforms, rotation, translation = out["bone_transforms"], out["rotation"], out["translation"]  # [F, H, B, 3, 4], [F, H, 3, 3], [F, H, 3]
        rest, weights = out["rest_vertices"], self.skin_weights  # [F, V, 3], [V, B]
        if chosen is not None:
            def gather(t):
                return t.gather(1, chosen.view(chosen.shape + (1,) * (t.dim() - 2)).expand(chosen.shape + t.shape[2:]))
            transforms, rotation, translation = gather(transforms), gather(rotation), gather(translation)
        if vertex_index is not None:
            rest, weights = rest[:, vertex_index], weights[vertex_index]
        frames, hypotheses, bones = transforms.shape[:3]
        blended = (weights @ transforms.reshape(frames * hypotheses, bones, 12)).view(frames, hypotheses, -1, 3, 4)  # [F, S, V', 3, 4]
        local = (blended[..., :3] * rest[:, None, :, None, :]).sum(-1) + blended[..., 3]  # [F, S, V', 3]
        return local @ rotation.transpose(-1, -2) + translation[:, :, None, :]

    def forward(self, images: torch.Tensor, masks: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """images [N, K, 3, R, R] linear RGB (masks [N, K, 1, R, R] for an 'image+mask' encoder) -> dict of tensors (F = N K frames, H hypotheses, V vertices, B bones):

        predicted_loss [F, H], rotation [F, H, 3, 3], translation [F, H, 3],
        azimuth / elevation [F, H], angles [F, H, B, 3] (bone Euler angles),
        raw_articulation [F, H, B, 3], bone_transforms [F, H, B, 3, 4] (skinning transforms in the
        object frame), rest_vertices [F, V, 3] / rest_joints [F, J, 3] (the deformed rest mesh and joints of each
        frame's clip),
        offsets [N, V, 3] (shape deformation), light_direction [F, 3],
        ambient [F], diffuse [F], albedo [F, V, 3],
        bone_features [F, H, B, D] (what the articulation network reads; the motion VAE reads them too),
        global_feature [F, G].
        """
        clips, frames_per_clip = images.shape[:2]
        frames = clips * frames_per_clip
        flat_masks = None if masks is None else masks.reshape((frames,) + masks.shape[2:])
        encoded = self.encoder(images.reshape((frames,) + images.shape[2:]), flat_masks)
        glob = encoded.global_feature  # [F, G]
        view = self.viewpoint(glob)
        light = self.light(glob)

        # one shape per clip, from the mean feature of its frames; joints move with the same field
        rest, joints = self.rest_vertices, self.rest_joints
        if self.deformation is not None:
            clip_feature = glob.view(clips, frames_per_clip, -1).mean(1)  # [N, G]
            field_out = self.deformation(torch.cat([rest, joints]), clip_feature)  # [N, V + J, 3]
            offsets, joint_offsets = field_out[:, : rest.shape[0]], field_out[:, rest.shape[0]:]
        else:
            offsets = rest.new_zeros((clips,) + rest.shape)
            joint_offsets = joints.new_zeros((clips,) + joints.shape)
        rest_frames = (rest + offsets).repeat_interleave(frames_per_clip, 0)  # [F, V, 3]
        joints_frames = (joints + joint_offsets).repeat_interleave(frames_per_clip, 0)  # [F, J, 3]

        # bone features of the rest skeleton under each hypothesis' root pose
        heads, tails = self.skeleton.segments(joints_frames)  # [F, B, 3] each
        def placed(points):  # [F, B, 3] object -> [F, H, B, 3] camera space
            world = points[:, None] @ view.rotation.transpose(-1, -2) + view.translation[:, :, None, :]
            return self._to_camera(world)
        features = self.bone_features(encoded.feature_map, glob, placed(heads), placed(tails))  # [F, H, B, D]
        angles, raw = self.articulation(features)  # [F, H, B, 3]

        # skinning transforms S_b = G_b(xi) G_b(xi*)^-1 of every hypothesis; `posed_vertices` applies them
        from ponymitsuba.rig.skinning import forward_kinematics

        transforms = forward_kinematics(joints_frames[:, None], self.skeleton, angles)[..., :3, :]  # [F, H, B, 3, 4]
        return {
            "predicted_loss": view.predicted_loss,
            "rotation": view.rotation,
            "translation": view.translation,
            "azimuth": view.azimuth,
            "elevation": view.elevation,
            "angles": angles,
            "raw_articulation": raw,
            "bone_transforms": transforms,
            "rest_vertices": rest_frames,
            "rest_joints": joints_frames,
            "offsets": offsets,
            "light_direction": light.direction,
            "ambient": light.ambient,
            "diffuse": light.diffuse,
            "albedo": self.albedo(glob, rest),
            "bone_features": features,
            "global_feature": glob,
        }
