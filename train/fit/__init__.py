"""`ponymitsuba fit`: test-time optimisation of one clip through the Mitsuba losses.

Per frame it optimises the root pose and the bone rotations (through the
SPEC constraint map); per clip the light (direction, ambient, diffuse), the
albedo, the rig refinement (joint offsets, skinning temperature) and, for
the built-in animal, its proportions (a scale per body axis). Losses (SPEC
section 5): mask L2, the two-sided inverse distance transform, RGB L1 on the
intersection of the eroded masks (Mitsuba's Lambertian shading), temporal
smoothness of the root pose and of the articulation velocities, a prior
against a camera below the animal (`camera_floor_weight`), and the
articulation / rig regularisers. It works in crop space: every crop is seen
by the SPEC camera (fov 25, distance 10) as in the public code, and the crop
box maps the result back to the full frame.

Schedule, and why:
1. headings: `hypotheses` initial yaws (the public code uses 4 quadrants),
   each fitted briefly (root pose only, mask losses, coarse resolution);
2. candidates: the `candidates` best headings and each one's depth-flipped
   twin (the pose mirrored through the plane facing the camera: for a
   left-right symmetric animal it casts the same orthographic silhouette,
   with the legs' sides swapped, so the masks alone can barely tell them
   apart), each started from its `library_motions` best-matching gait library
   motions. Each gets a short articulated fit with shading (perspective,
   occlusion order and shading separate the twins);
3. the `coarse_candidates` lowest-loss candidates' coarse fits (with the discrete moves
   halfway and at the end: tail pivot (halfway; both times for a tail strand with
   `strand_tail_side`), bone grid search, leg exchange, propagation of parts between frames;
   their candidates on the search mesh where `search_faces` is set), then each
   one's fine fit at full resolution and a lower learning rate (`fine_lr`) for its first
   `fine_race_steps`; the lowest loss there finishes the fine fit and is written
   (`finish_finalists`; off: only the lowest loss after the coarse stage is finished). The
   start decides the basin, and the loss in the fine fit tells good basins from bad ones best,
   so several starts go this far;
4. optionally, a last bone search from the fine fit's settled pose and a polish (`polish_steps`);
5. optionally (`depth_twin_steps`), the finished fit's depth twin (the whole posed animal
   mirrored through the plane facing the camera) settled beside it, the lower loss kept: the
   heading stage's twin is compared before either side has its legs, this one after.

`restarts` runs the whole schedule that many times with other seeds and
writes the run whose final image loss (one shared scoring render) is lowest.

Writes under --out: poses.json (per frame: root pose, bone rotations, and a
3x4 `projection` from the posed mesh's homogeneous coordinates to
full-frame pixels, u right, v down), meshes/<frame:07d>.ply (the input mesh
posed, with its vertex count and order), overlays/<frame:07d>.png (the fit
shaded over the full frame, the target mask's outline in green) and
overlays.mp4, metrics.json (mask IoU per frame; with the clip's ground
truth, the independent `fit_score` figures: mask IoU of the written meshes
and PCK@0.1 of the landmarks).

The package: `config` (FitConfig), `context` (the targets and the `FitContext` every part
shares), `model` (ClipModel), `objective` (renders and losses, through `ponymitsuba.losses`),
`searches` (the discrete moves), `schedule` (the stages, the restarts, `fit_clip`) and
`outputs` (what is written).
"""

from ponymitsuba.train.fit.config import FitConfig
from ponymitsuba.train.fit.context import FitContext, Targets, clip_targets
from ponymitsuba.train.fit.model import ClipModel, depth_flipped_root, initial_albedo
from ponymitsuba.train.fit.objective import clip_loss, frame_costs, image_terms, render_clip, score
from ponymitsuba.train.fit.outputs import full_frame_overlay, write_outputs
from ponymitsuba.train.fit.schedule import (
    FitInputs,
    Optimiser,
    SeedStream,
    crop_fov,
    fit_clip,
    fit_inputs,
    fit_once,
    prepare_fit_instance,
    run_length,
    run_seed,
    search_widths,
    stage_params,
)
from ponymitsuba.train.fit.searches import (
    BONE_SEARCH_GROUPS,
    LEG_SWAPS,
    PROPAGATED_PARTS,
    SPLIT_TAIL_BONE_SEARCH_GROUPS,
    TAIL_BONE,
    TAIL_ROOT_OFFSETS,
    bone_search_groups,
    choose_leg_sides,
    keep_depth_side,
    library_motions,
    make_depth_twin,
    mirrored_legs,
    mirrored_pose,
    pose_library,
    propagate_parts,
    search_bones,
    search_tail_root,
    shading_costs,
    smooth_choice,
    swap_legs_where_better,
)

__all__ = [
    "BONE_SEARCH_GROUPS", "LEG_SWAPS", "PROPAGATED_PARTS", "SPLIT_TAIL_BONE_SEARCH_GROUPS", "TAIL_BONE", "TAIL_ROOT_OFFSETS",
    "ClipModel", "FitConfig", "FitContext", "FitInputs", "Optimiser", "SeedStream", "Targets",
    "bone_search_groups", "choose_leg_sides", "clip_loss", "clip_targets", "crop_fov", "depth_flipped_root", "fit_clip", "fit_inputs", "fit_once", "frame_costs",
    "full_frame_overlay", "image_terms", "initial_albedo", "keep_depth_side", "library_motions", "make_depth_twin", "mirrored_legs", "mirrored_pose", "pose_library",
    "prepare_fit_instance", "propagate_parts", "render_clip", "run_length", "run_seed", "score", "search_bones",
    "search_tail_root", "search_widths", "shading_costs", "smooth_choice", "stage_params", "swap_legs_where_better", "write_outputs",
]
