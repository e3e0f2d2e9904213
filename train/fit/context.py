"""What every part of one clip's fit shares: the targets at a size (`Targets`) and the context
(`FitContext`: the config, the instance, its rest mesh, the crop camera and both sizes' targets)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ponymitsuba.train.fit.config import FitConfig


@dataclass
class Targets:
    """The clip's target frames at one crop size."""

    masks: torch.Tensor  # [T, R, R]
    dts: torch.Tensor  # [T, 2, R, R]: outside distance, inside distance (/ R)
    images: torch.Tensor  # [T, R, R, 3] linear RGB
    resolution: int
    tips: torch.Tensor | None = None  # [T, K, 2] pixels, NaN rows past a frame's tips: `silhouette_tips` (`frame_tips`)

    def repeat(self, copies: int) -> Targets:
        """The frames `copies` times over ([copies T, ...]), to score that many candidate poses of the clip at once."""
        repeated = (x.repeat((copies,) + (1,) * (x.ndim - 1)) for x in (self.masks, self.dts, self.images))
        return Targets(*repeated, self.resolution, None if self.tips is None else self.tips.repeat(copies, 1, 1))

    def frame_tips(self) -> torch.Tensor:
        """The tips of every frame's target silhouette [T, K, 2] (pixels, `ponymitsuba.silhouette_tips`; NaN rows
        past a frame's own), found once."""
        if self.tips is None:
            from ponymitsuba.silhouette_tips import silhouette_tips

            found = [silhouette_tips(mask.numpy() > 0.5) for mask in self.masks]
            self.tips = torch.full((len(found), max([len(f) for f in found] + [0]), 2), float("nan"))
            for frame, tips in enumerate(found):
                self.tips[frame, : len(tips)] = torch.as_tensor(tips, dtype=torch.float32)
        return self.tips


def clip_targets(frames, resolution: int) -> Targets:
    """The targets of a clip's frames (`ClipSequence.frame`: mask, both distance transforms, image) at `resolution`."""
    def resize(x: torch.Tensor) -> torch.Tensor:  # [T, C, R0, R0] -> [T, C, R, R]
        return x if x.shape[-1] == resolution else torch.nn.functional.interpolate(x, size=(resolution, resolution), mode="area")

    masks = resize(torch.tensor(np.stack([f.mask for f in frames]))[:, None])[:, 0]
    dts = resize(torch.tensor(np.stack([np.stack([f.dt, f.dt_inside]) for f in frames])))
    images = resize(torch.tensor(np.stack([f.image for f in frames])).permute(0, 3, 1, 2)).permute(0, 2, 3, 1)
    return Targets(masks.float(), dts.float(), images.contiguous().float(), resolution)


def search_mesh(rest: torch.Tensor, faces: torch.Tensor, target_faces: int | None) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """The fit mesh decimated to about `target_faces` faces on a subset of its vertices: (indices [V'] into
    `rest` [V, 3], faces [F', 3] indexing those), or (None, None) when no decimation is asked or needed."""
    from ponymitsuba.errors import MeshError
    from ponymitsuba.mesh.clean import CleanOptions, clean_mesh
    from ponymitsuba.mesh.types import TriMesh

    if target_faces is None or int(target_faces) >= len(faces):
        return None, None
    result = clean_mesh(TriMesh(rest.detach().double().numpy(), faces.numpy(), name="fit mesh"),
                        CleanOptions(target_faces=int(target_faces), optimal_placement=False))
    index = np.asarray(result.cleaned_to_input)
    if (index < 0).any():  # pymeshlab moved a vertex after all
        raise MeshError(f"the search mesh at {target_faces} faces has {int((index < 0).sum())} vertices that are not the fit mesh's", "fit mesh")
    return torch.as_tensor(index, dtype=torch.long), torch.as_tensor(result.mesh.faces, dtype=torch.long)


def _default_world_to_camera() -> np.ndarray:
    from ponymitsuba.scenes.camera import Camera

    return Camera().world_to_camera  # the same at every image size


TIP_LANDMARKS = ("front_left_hoof", "back_left_hoof", "back_right_hoof", "front_right_hoof", "nose", "tail")
"""The mesh's end points (`mesh.landmarks`, by geometry alone) matched to the target silhouette's tips (`FitConfig.tip_weight`)."""


@dataclass
class FitContext:
    """What every step, search and stage of one clip's fit shares.

    `fine` and `coarse` are the targets at the fine and the coarse size (None where a caller
    scores its own targets); `rest`, `faces` and `w2c` follow from the instance and the camera."""

    cfg: FitConfig
    instance: object  # `ponymitsuba.instance.Instance`, skinned as the public code
    fov: float  # horizontal field of view of the crops (degrees), `crop_fov`
    proportions: bool = False  # a scale per body axis is fitted
    fine: Targets | None = None
    coarse: Targets | None = None
    world_to_camera: np.ndarray = field(default_factory=_default_world_to_camera)  # [4, 4]
    rest: torch.Tensor = field(init=False)  # [V, 3]
    faces: torch.Tensor = field(init=False)  # [F, 3]
    w2c: torch.Tensor = field(init=False)  # [4, 4] float32
    search_vertices: torch.Tensor | None = field(init=False)  # [V'] indices into `rest` of the search mesh (None: the fit mesh)
    search_faces: torch.Tensor | None = field(init=False)  # [F', 3] the search mesh's faces, indexing `search_vertices`
    tail_strand: object = field(init=False)  # `rig.tail.TailStrand` of a hanging tail (`FitConfig.tail_strand`), else None
    end_vertices: torch.Tensor = field(init=False)  # [6] indices into `rest`: the hooves, nose and tail tip (`TIP_LANDMARKS`)

    def __post_init__(self) -> None:
        self.rest = self.instance.rest_vertices
        self.faces = torch.as_tensor(self.instance.mesh.faces)
        self.w2c = torch.tensor(self.world_to_camera, dtype=torch.float32)
        self.search_vertices, self.search_faces = search_mesh(self.rest, self.faces, self.cfg.search_faces)
        from ponymitsuba.mesh.landmarks import NAMES, landmark_vertices

        landmarks = landmark_vertices(self.rest.detach().numpy())
        self.end_vertices = torch.tensor([landmarks[NAMES.index(name)] for name in TIP_LANDMARKS], dtype=torch.long)
        from ponymitsuba.rig.tail import hanging_tail_strand

        self.tail_strand = hanging_tail_strand(self.instance) if self.cfg.tail_strand else None

    @property
    def tail_max_angle_deg(self) -> float:
        """The tail bone's flexion range of this fit (`FitConfig.tail_max_angle_deg`)."""
        from ponymitsuba.train.fit.config import STRAND_MAX_ANGLE_DEG

        if self.cfg.tail_max_angle_deg is not None:
            return float(self.cfg.tail_max_angle_deg)
        return STRAND_MAX_ANGLE_DEG if self.tail_strand is not None else float(self.cfg.max_angle_deg)

    @property
    def shade(self) -> bool:
        """Whether the fit's articulated stages and searches render colour (an RGB loss is on)."""
        return self.cfg.rgb_weight > 0

    @property
    def frames(self) -> int:
        return int(self.fine.masks.shape[0])
