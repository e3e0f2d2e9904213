"""Networks of the per-frame model (stage 1): encoders, heads, bone features, articulation, shape deformation.

Torch only: rendering happens in the training stage, on the model's outputs.
"""

from ponymitsuba.model.articulation import ArticulationConfig, ArticulationNetwork, BoneFeatures, sample_feature_map
from ponymitsuba.model.deformation import DeformationConfig, ShapeDeformation
from ponymitsuba.model.encoder import (
    ConvEncoder,
    DinoEncoder,
    EncoderConfig,
    EncoderOutput,
    VisionTransformer,
    build_encoder,
    load_vit_weights,
)
from ponymitsuba.model.heads import AlbedoConfig, AlbedoHead, LightHead, ViewpointConfig, ViewpointHead
from ponymitsuba.model.per_frame import PerFrameModel, PerFrameModelConfig, select_hypothesis

__all__ = [
    "AlbedoConfig", "AlbedoHead", "ArticulationConfig", "ArticulationNetwork", "BoneFeatures", "ConvEncoder",
    "DeformationConfig", "DinoEncoder", "EncoderConfig", "EncoderOutput", "LightHead", "PerFrameModel",
    "PerFrameModelConfig", "ShapeDeformation", "ViewpointConfig", "ViewpointHead", "VisionTransformer",
    "build_encoder", "load_vit_weights", "sample_feature_map", "select_hypothesis",
]
