"""`FitConfig`: how `fit` fits one clip. What each field does is said here; why a default is what
it is (the runs that chose it) is in docs/experiments/2026-12-17-fit-package.md and the logs it
points to."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from ponymitsuba.errors import InputError
from ponymitsuba.scenes.pbr import PbrOptions

SHADINGS = ("shading", "pbr")
LEG_SIDE_COST = ("cost",)
"""`FitConfig.leg_side_kind` beside the image distances: the frames' whole search cost."""
LEG_SIDE_SETTLES = ("all", "pair")
STRAND_MAX_ANGLE_DEG = 150.0
"""The tail bone's flexion range of a fit that binds a hanging tail's strand (`FitConfig.tail_max_angle_deg` None)."""
BEHAVIOUR_BEFORE_THE_FIELD = {"fine_race_steps": 0, "leg_grid": "top_mid", "tip_weight": 0.0, "symmetric_rig": False, "rgb_level": None,
                              "strand_tail_side": False, "tail_strand": False, "tail_bend_deg": 0.0,
                              "heading_elevation_deg": 0.0, "candidate_articulation_lr_scale": None, "camera_floor_weight": 0.0}
"""`FitConfig` fields whose default is not what the fit did before the field existed: the value that did."""


@dataclass
class FitConfig:
    """How to fit one clip."""

    resolution: int = 128
    """Crop size of the fine stage (pixels)."""
    coarse_resolution: int = 64
    """Crop size of the heading, candidate and coarse stages."""
    frame_fov_deg: float | None = 25.0
    """Horizontal field of view of the original frames (the camera that filmed the clip). A crop
    of side s of a frame W pixels wide then spans 2 atan(tan(fov / 2) s / W); the clip's crops are
    rendered with their median span. None: the public code's convention, every crop seen with
    the SPEC's 25 degrees whatever its size (wrong perspective for small crops)."""
    fit_faces: int | None = 5000
    """Decimate a larger instance mesh to about this many faces for fitting (the input mesh is
    still the one posed and written); None fits the cleaned mesh as it is."""
    search_faces: int | None = 2500
    """Score the discrete moves' candidates (gait library, leg exchanges, grid and tail-pivot
    searches, propagation: `frame_costs`) on the fit mesh decimated to about this many faces,
    keeping a subset of its vertices, so that each candidate's scene builds faster (Mitsuba
    rebuilds the whole batch scene, about 1 us a triangle, for every chunk of candidates); the
    Adam stages, the finalists' scores and the outputs use the whole fit mesh. None (`--set
    search_faces=null`): the fit mesh.
    At 1,500 faces the built-in animal's thin tail loses its tip and the grid search poses the
    tail wrong; 2,500 keeps it (docs/experiments/2026-12-23-fit-search-faces-2500.md)."""
    hypotheses: int = 16
    """Initial yaws tried, evenly spaced over 360 degrees. At 8 (45 degrees apart) a heading between
    two of them reached its side only as a depth-flipped candidate, started below the animal."""
    heading_elevation_deg: float = 15.0
    """How far above the animal the headings start the camera (degrees): each heading's root is its
    yaw, then turned about the camera's right axis so that the camera looks down on the back by this
    much (animals are filmed from above or level, rarely from below; stage 1's viewpoint head centres
    its elevation at the same 15, `ViewpointConfig.elevation_centre_deg`); a depth-flipped candidate
    starts as far below (the exact mirror of its heading's silhouette). Started level, the fits
    stayed within a few degrees of level whatever the camera (a view from 40 degrees up fitted at
    15) and the legs of the higher views took the wrong poses; 0: level, as before."""
    camera_floor_weight: float = 2.0
    """Weight of the prior against a camera below the animal (`objective.camera_floor_term`): per frame,
    the squared amount (radians) by which the camera's elevation over the posed animal falls under
    `camera_floor_deg`, in every loss the fit scores by. A depth-flipped pose casts nearly the same
    silhouette seen from below, with the legs' sides exchanged, and its candidate can win the race
    from 12 degrees below (animals are filmed from above or level); at 2, 12 degrees below costs 0.09,
    about a third of a finalist's loss. 0: off."""
    camera_floor_deg: float = 0.0
    """The lowest camera elevation (degrees; negative: from below) that `camera_floor_weight` leaves
    free."""
    hypothesis_steps: int = 20
    """Root-only steps per heading."""
    candidates: int = 2
    """Best headings kept; each is tried with its depth-flipped twin (0: keep the best heading only)."""
    candidate_steps: int = 40
    """Articulated steps per candidate."""
    candidate_articulation_lr_scale: float | None = 3.0
    """`articulation_lr_scale` of the candidates' brief fits alone (None: the same as the rest of the
    fit). A candidate starts from a gait library motion; at the full factor its 40 steps can swing the
    legs out of a motion that was already in the right phase before the coarse stage ranks it. The
    rest of the fit keeps the full factor: there a gentler step left a hanging tail in the rump."""
    coarse_steps: int = 80
    """Adam steps of the coarse stage."""
    coarse_candidates: int = 3
    """Candidates (the best after their brief fits) that each go through the coarse stage and its
    searches; the finalists. Which basin a fit ends in is decided by its start, so several starts
    go this far (see `finish_finalists` for which one is written)."""
    finalist_reruns: int = 0
    """More finalists that are the first one again, from the same start: the coarse stage's Adam
    steps take other samples, so its path through the coarse stage and the searches, and the basin
    it ends in, differ (fits grown from one candidate have ended up to 0.045 apart in loss). Each
    costs a finalist's coarse stage, searches and race. Only with `finish_finalists` on (off: ignored)."""
    library_motions: int = 2
    """Gait library motions tried per start (heading and twin), the best-matching first: each is
    its own candidate (`searches.library_motions`)."""
    library_phases: int = 24
    """Phases of each gait's cycle in the gait library (`searches.pose_library`), evenly spaced: a library
    motion's phase at frame 0 and its step a frame are whole multiples of one."""
    library_max_step: float = 0.125
    """The fastest a library motion runs through its cycle, in cycles a frame either way (the steps are the
    whole phases up to it). The built-in gaits at 10 frames a second take 0.08-0.12 (walk), 0.12-0.17
    (trot) and 0.18-0.24 (gallop) cycles a frame."""
    pose_library: bool = True
    """Start each candidate from the gait library's motion (walk, trot or gallop, either lead, a
    phase and a phase rate) that matches the clip best, when it beats the rest pose."""
    leg_swaps: bool = True
    """Halfway through and at the end of the coarse stage, try exchanging the left and right
    legs (front pair, back pair) per frame and keep what lowers the loss (see `mirrored_legs`)."""
    leg_swap_smoothness: float = 0.0
    """Weight of the squared change between frames of the legs' angles (radians) when the exchanges
    are chosen, over the whole clip by dynamic programming (`smooth_choice`): a leg keeps its side
    unless the image pays for the jump. 0: each frame chooses its own exchange."""
    leg_side_steps: int = 0
    """At the end of the schedule, test the other side of each leg pair: the finished fit with its
    front (then its back) legs exchanged in every frame (`mirrored_legs`) is fitted this many steps
    (`leg_side_settle`) while the fit makes as many more fine steps of its own, and each frame then keeps the side whose
    render matches the frame's shading better (`leg_side_kind`), chosen over the clip with
    `leg_side_switch_cost` per change of side (`searches.choose_leg_sides`); the fit then makes this
    many steps again. The two sides cast nearly the same silhouette; where the legs cross, the near
    leg's edges over the far one are in the shading, and the exchanged start needs these steps to
    settle before it can be compared. Costs (pairs + 2) x this many fine steps. 0: off."""
    depth_twin_steps: int = 0
    """At the end of the schedule, test the fit's depth twin: the posed animal mirrored through the
    plane facing the camera (`searches.make_depth_twin`: the root turned as the heading stage's
    twin, every bone mirrored, the left and right legs exchanged), which casts the same silhouette
    up to perspective and shows the animal's other side with the legs' sides swapped. The twin
    is fitted this many fine steps while the fit makes as many of its own, and the lower
    `objective.score` is kept. The two differ by perspective, and by the shading where the animal
    or its light is not left-right symmetric; the twin starts with its ends drawn at the fit's
    scale (one end nearer the camera than it was) and needs these steps to settle before the loss
    can compare them. Costs 2 x this many fine steps. 0: off."""
    leg_side_kind: str = "ssim"
    """How `leg_side_steps` compares the sides per frame: an image distance (a `losses.image_loss` kind,
    linear colours, on the solid overlap of the render and the frame), or "cost": the frame's whole cost
    as the searches score it (`objective.frame_costs`: mask, distance transform, RGB at
    `choice_rgb_weight`, tips), which also sees where a settled side's silhouette is worse."""
    leg_side_settle: str = "all"
    """What the exchanged copies of `leg_side_steps` fit while they settle: "all", every parameter at
    `fine_lr` (the copy of the winner as it is); "pair", the exchanged pair's six bones alone at `lr`
    (times `articulation_lr_scale`), the rest of the pose, the rig and the light held, so that the
    sides differ by the pair alone and its legs can travel to their silhouettes in the steps given."""
    leg_side_switch_cost: float = 0.05
    """What a change of side between two frames costs when `leg_side_steps` chooses the sides over
    the clip, in `leg_side_kind`'s units: a side that one frame's shading prefers by less stays
    with its neighbours'. 0: each frame chooses alone."""
    leg_side_significance: float = 3.0
    """How far above the render's noise the shading gain of the frames `leg_side_steps` would exchange
    must be: the sum of their gains must exceed this many times the spread of the same distance
    between two renders of the fit itself (other seeds), over as many frames; else the pair keeps its
    side. The sides of a clip whose legs barely cross differ by about that noise. 0: any gain."""
    propagate_reach: int = 3
    """Halfway through and at the end of the coarse stage, try in every frame each part's angles
    (the tail, each leg: all its bones and axes) from the frames up to this many away, and keep
    the clip-level choice where it lowers the loss (`searches.propagate_parts`): a part that went
    astray in a few frames while its neighbours found it gets their pose back. 0: off."""
    bone_search: bool = True
    """Halfway through and at the end of the coarse stage, search the tail's and each leg's
    angles on a grid in every frame (`bone_search_groups`) and keep the clip-level choice
    (`search_smoothness`) where it lowers the loss: parts that cast no silhouette edge near
    their target get no gradient from the masks."""
    search_smoothness: float = 0.1
    """Weight of the squared change between frames of the searched angles (radians) when the grid
    search chooses them, over the whole clip by dynamic programming (`smooth_choice`); 0: each
    frame on its own. A part the frame's image cannot place (a leg behind another) then follows
    its neighbours."""
    leg_grid: str = "top_mid"
    """The bones of each leg that the grid search turns (`searches.LEG_GRIDS`): "top_mid", the top and
    middle bones' flexion; "mid_foot", the middle and foot bones'; "both", the first for every leg and
    then the second (the legs' grid search takes twice as long)."""
    split_tail_search: bool = True
    """Search the tail's two flexions and then its side angle (`SPLIT_TAIL_BONE_SEARCH_GROUPS`: 53
    poses a frame) instead of all three on one grid (240), and the tail pivot's places with the
    flexion alone (8 poses a place instead of 40)."""
    tail_strand: bool = True
    """For a hanging tail (`rig.tail.is_hanging_tail`), find the tail's strand on the mesh, pivot the
    tail bone where it leaves the body and bind the strand to it alone (`rig.tail`): with the
    heuristic rig the tail bone lies inside the thigh and turning it bends the rump."""
    tail_max_angle_deg: float | None = None
    """Range of the tail bone's flexion in the constraint map; the grid searches extend the tail's grid to it
    (steps of 25 degrees past 85). None: `STRAND_MAX_ANGLE_DEG` where a hanging tail's strand is bound
    (`tail_strand`: it turns by 100-145 degrees to stream out behind a gallop), else `max_angle_deg`."""
    tail_root_search: bool = True
    """Halfway through the coarse stage, try moving the tail bone's pivot (a clip-wide change of
    the rig, see `searches.TAIL_ROOT_OFFSETS`) and keep the place whose best tail angles lower
    the loss; with a tail strand bound (`tail_strand`) the pivot stays where the strand leaves the
    body and only the tail's angles are searched there (`strand_tail_side`)."""
    strand_tail_side: bool = True
    """With a tail strand bound (`tail_strand`), the tail-pivot search scores the tail bone's flexion and side
    angle together (12 x 5 poses a frame instead of 12, at the strand's range) and runs after both halves of the coarse stage, not
    the first alone: a tail hidden in the body casts no silhouette edge, and a grid of its flexion alone
    leaves it hidden where its side angle is off too (docs/experiments/2026-12-24-fit-strand-tail-side.md).
    False: the flexion alone, once."""
    tail_bend_deg: float = 90.0
    """With a tail strand bound (`tail_strand`), a second joint inside the strand (`rig.tail.StrandBend`,
    `rig.tail.BEND_AT` of the way to the tip): per frame its flexion and side angle, each within this many
    degrees, fitted with the articulation (under its smoothness and regulariser) and written into the meshes.
    A strand bound to the tail bone alone keeps the rest mesh's tail shape, and a gallop's streaming tail
    hooks down at its tip in some frames (docs/experiments/2026-12-24-fit-smoothness-tail-bend.md). 0: a rigid strand."""
    tail_straight_search: bool = False
    """With a tail bend (`tail_bend_deg` > 0), the tail-pivot search scores its grid twice, with the bend as
    fitted and with the strand straight, and takes per frame the better one (metrics.json's
    `search.tail_root[].straightened` counts the frames straightened): a bend curled into the body
    hides the strand from every pivot angle, and Adam cannot find a hidden tail's edge to pull on."""
    tail_bend_multiplier: float = 1.0
    """Factor of the bend's raw values before their tanh (angle = `tail_bend_deg` tanh(factor raw)). The bend is
    in the articulation's Adam group, whose rate (`articulation_lr_scale`) makes up for the bones' constraint
    map scaling its raw values by 0.1 (`constrain_articulation`); at 1 the bend turns up to 10 times faster a
    step than a bone does, at 0.1 at the bones' pace (one seed on the horse clips: visible PCK 0.877 against 0.866,
    docs/experiments/2026-12-25-fit-search-smoothness-and-seeds.md; not the default until more seeds say so)."""
    fine_steps: int = 120
    """Adam steps of the fine stage."""
    polish_steps: int = 0
    """After the fine stage, search the bone groups once more at the fine size (when `bone_search`
    is on) and polish the fit with this many steps at `fine_lr` (0: neither)."""
    finish_finalists: bool = True
    """Run the fine stage (and polish) on every finalist and write the one with the lowest loss
    after it; off: only the finalist with the lowest loss at the end of the coarse stage gets
    it (the fine stage then runs once instead of `coarse_candidates` times)."""
    fine_race_steps: int = 40
    """With `finish_finalists`: every finalist gets this many fine steps, and only the one with the
    lowest loss then finishes the fine stage (its Adam going on) and the polish; 0 (or at least
    `fine_steps`): every finalist goes through the whole fine stage before the choice. The
    finalists' order after the fine stage is the one that tells their basins apart, and it is
    settled early in the stage (`fine_score_every` logs it)."""
    fine_score_every: int = 0
    """Score every finalist at the fine size every this many fine steps (and at the end) into the
    fit log (metrics.json's `search.fine_scores`: how early the finalists' order settles, to choose
    `fine_race_steps`); 0: off. Each score is one render without gradients."""
    lr: float = 0.03
    """Adam learning rate (radians / mesh units / raw values) of the search and the coarse stage."""
    fine_lr: float = 0.01
    """Adam learning rate of the fine stage and the polish (their articulation's too, times
    `articulation_lr_scale`)."""
    articulation_lr_scale: float = 10.0
    """Learning-rate factor of the bone rotations' raw values: the constraint map scales them by
    0.1 before its tanh (it was made for network outputs), so at the base rate a leg could swing
    by under 0.2 degrees a step."""
    mask_weight: float = 10.0
    """Mask L2 (SPEC section 5)."""
    dt_weight: float = 100.0
    """Inverse distance transform, both sides (predicted outside, missed inside: `losses.mask_two_sided_dt`)."""
    rgb_weight: float = 1.0
    """Weight of the RGB loss, by default L1 on the intersection of the eroded masks (0: mask-only fit, no light
    or albedo)."""
    rgb_level: float | None = 0.15
    """Calibrate the RGB loss's weight to the clip: after the candidates stage the fit renders its best
    candidate once at the fine size, measures its RGB distance r (the mean over the frames of the RGB loss,
    unweighted) and from then on weighs the RGB loss by `rgb_level` / r, kept within [`rgb_weight`,
    `rgb_max_weight`] (metrics.json's `search.rgb_weight`): the weight of a Laplace likelihood of the
    colours whose scale is the clip's own residual. Where the shading model explains the frames (the
    benchmark's clips, rendered by Lambertian shading: r 0.013-0.065) the shading, which tells the leg in
    front from the one behind where a pair crosses, weighs 2.3-5 times more; where it cannot (real
    footage, a coat that one albedo does not explain: r 0.09-0.11) the weight stays at 1.35-1.6, and the
    silhouettes are not bent towards colours the model cannot make (docs/experiments/2026-12-24-fit-rgb-level.md).
    Each restart calibrates its own run; the restarts are compared at `rgb_weight`. None: `rgb_weight`
    throughout."""
    rgb_max_weight: float = 5.0
    """The most the calibration (`rgb_level`) may raise the RGB loss's weight to (a larger `rgb_weight` is kept
    as it is). Higher, the shading pulls the clips whose colours the model explains best off their
    silhouettes (docs/experiments/2026-12-24-fit-rgb-level.md)."""
    search_rgb_weight: float | None = None
    """Weight of the RGB loss in the scores of the fit's discrete choices alone: the searches' per-frame costs
    (`objective.frame_costs`: poses, bone grids, leg exchanges, propagation) and the finalists' and restarts'
    scores (`objective.score`); the gradient steps keep `rgb_weight`. A left and a right leg cast nearly the
    same silhouette, and the choice between them is made by these scores; a heavy shading term in the
    gradient steps bends real footage's silhouettes toward an albedo that cannot explain its coat.
    None: `rgb_weight`. Needs `rgb_weight` > 0 (the light and albedo are fitted only then). At 10 it kept a
    real video's silhouettes but lost legs on the fit benchmark's quick subset (docs/experiments/
    2026-12-22-fit-search-rgb-weight.md), hence off."""
    rgb_kind: str = "l1"
    """Distance of the RGB loss (`losses.image_loss`): "l1", "l2", "charbonnier", "ssim", "ms_ssim" or "gradient"."""
    rgb_space: str = "linear"
    """Colour space of the RGB loss: "linear" or "srgb"."""
    rgb_region: str = "mask"
    """Pixels of the RGB loss: "mask" (where both the target and the render (coverage > 0.5), each eroded by a
    pixel, are solid: `losses.solid_overlap`; mean over those pixels) or "full" (the whole crop, render and target
    over black)."""
    shading: str = "shading"
    """Render mode of the colour renders (the stages with an RGB loss and their searches): "shading"
    (Mitsuba's closed-form Lambertian model, batched; today's default) or "pbr" (physically based:
    shadows, sky or environment map, the BSDF of `pbr`, frame by frame through the projective
    integrators, docs/rendering.md). Either way the light's direction, ambient (the sky's radiance
    under pbr) and diffuse (the sun's intensity) and the albedo are fitted; under pbr with the
    principled BSDF its roughness too, from `pbr.roughness`. The mask-only renders (headings) are
    the same in both."""
    pbr: PbrOptions = field(default_factory=PbrOptions)
    """Options of the "pbr" shading (`scenes.pbr.PbrOptions`: integrator, bsdf, roughness, envmap, ...),
    e.g. `--set shading=pbr --set pbr.bsdf=principled`; unused under "shading"."""
    tip_weight: float = 0.05
    """Weight of the tip term (`objective.tip_term`, per frame): the tips of the target silhouette (`silhouette_tips`:
    hooves, a streaming tail's tip) matched one to one to the mesh's projected hooves, nose and tail tip, summed
    distances in crop widths. A leg laid on its partner's silhouette leg, or a tail hidden in the rump, leaves a
    target tip unmatched, which the mask terms hardly price (a thin part has few pixels, little depth). It is part
    of every loss the fit scores by (the stages, the searches, the finalists). 0: off (the fit before 2026-12-21's evening)."""
    smooth_weight: float = 0.1
    """Weight of the temporal smoothness of the root pose (squared steps) and of the articulation (squared
    accelerations, `losses.articulation_smoothness`). 1.0 before 2026-12-24's night: it held a gallop's legs
    back where they cross, and a bounce is smoother than a crossing
    (docs/experiments/2026-12-24-fit-smoothness-tail-bend.md)."""
    max_angle_deg: float = 90.0
    """Range of every bone angle in the constraint map (`constrain_articulation`; the legs' side
    and twist angles get 0.3 of it). The public code's 60 degrees suit network outputs; a
    galloping horse's legs and tail swing further."""
    articulation_weight: float = 0.1
    """mean(xi^2) regulariser of the bone rotations."""
    rig_weight: float = 1.0
    """Regulariser of the joint offsets (mean squared offset from the heuristic joints)."""
    refine_rig: bool = True
    """Optimise joint offsets and skinning temperature."""
    symmetric_rig: bool = True
    """Keep the refined rig left-right symmetric (`RigRefinement(symmetric=True)`): a joint and its mirror-side
    partner move as mirror images and the spine stays on the midline. Free, the refinement has made a fit's
    left and right legs differ by up to a fifth of the body's size, which lets a fit with the legs' sides
    exchanged match the silhouettes as well as the right one. Off: the fit before 2026-12-21's evening."""
    proportions: bool | None = None
    """Optimise a scale per body axis of the instance; None: only for the built-in animal."""
    frames: int | None = None
    """Fit the first N frames of the clip (None: all)."""
    seed: int = 0
    """Seed of the renderer's samples (every render's seed is derived from it: `schedule.SeedStream`)."""
    restarts: int = 1
    """Independent runs of the whole schedule (run r with seed `seed + r`); the one with the lowest
    image loss, every run scored by the same render at the fine size, is written."""
    deterministic: bool = False
    """Run the Adam steps' renders on one thread (`backend.kernel_threads`) so that a fit on a fixed
    seed is bit-identical to the next run of it. With drjit's threads a step's atomic sums come in a
    varying order: two runs of one seed part in the 7th digit of the second step's gradients, in
    the 4th of the first heading's loss, and then take other paths through the searches. The
    searches' batched scoring renders sum in a fixed order and keep both cores; a step costs about
    1.3x (coarse) to 1.6x (fine), the whole fit 1.3-1.4x on 2 cores. LLVM variant only (CUDA's
    atomics are not ordered by it)."""
    video_fps: float = 10.0
    """Frame rate of overlays.mp4."""

    @classmethod
    def from_record(cls, record: dict) -> FitConfig:
        """The config a fit recorded (poses.json's "config"): a field it lacks (added since) at the value that
        behaves as the fit did before the field existed (`BEHAVIOUR_BEFORE_THE_FIELD`, else its default); unknown
        fields (removed since) and the render options' nested `pbr` group (which chose no geometry) left out."""
        known = {f.name for f in fields(cls)} - {"pbr"}
        before = {k: v for k, v in BEHAVIOUR_BEFORE_THE_FIELD.items() if k not in record}
        return cls(**before, **{k: v for k, v in record.items() if k in known})

    def validate(self) -> None:
        for name in ("resolution", "coarse_resolution", "hypotheses", "restarts"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"fit: {name} must be >= 1, got {getattr(self, name)}")
        for name in ("hypothesis_steps", "candidates", "candidate_steps", "coarse_steps", "fine_steps", "polish_steps", "coarse_candidates", "finalist_reruns", "propagate_reach",
                     "fine_race_steps", "fine_score_every", "depth_twin_steps", "leg_side_steps"):
            if int(getattr(self, name)) < 0:
                raise InputError(f"fit: {name} must be >= 0, got {getattr(self, name)}")
        positive = ("lr", "fine_lr", "tail_bend_multiplier", "articulation_lr_scale") + (() if self.candidate_articulation_lr_scale is None
                                                                                         else ("candidate_articulation_lr_scale",))
        for name in positive:
            if not (getattr(self, name) > 0 and math.isfinite(getattr(self, name))):
                raise InputError(f"fit: {name} must be positive, got {getattr(self, name)}")
        for name in ("smooth_weight", "rgb_weight", "rgb_max_weight", "tip_weight", "leg_side_significance", "leg_side_switch_cost", "camera_floor_weight"):
            if not (getattr(self, name) >= 0 and math.isfinite(getattr(self, name))):
                raise InputError(f"fit: {name} must be >= 0, got {getattr(self, name)}")
        if not (-90.0 <= self.heading_elevation_deg <= 90.0):
            raise InputError(f"fit: heading_elevation_deg must be in [-90, 90] (0: a level camera), got {self.heading_elevation_deg}")
        if not (-90.0 <= self.camera_floor_deg <= 90.0):
            raise InputError(f"fit: camera_floor_deg must be in [-90, 90], got {self.camera_floor_deg}")
        if not (0.0 <= self.tail_bend_deg <= 180.0):
            raise InputError(f"fit: tail_bend_deg must be in [0, 180] (0: a rigid tail strand), got {self.tail_bend_deg}")
        if self.rgb_level is not None and not (self.rgb_level > 0 and math.isfinite(self.rgb_level)):
            raise InputError(f"fit: rgb_level must be None or positive, got {self.rgb_level}")
        if self.search_rgb_weight is not None:
            if not (self.search_rgb_weight >= 0 and math.isfinite(self.search_rgb_weight)):
                raise InputError(f"fit: search_rgb_weight must be None or >= 0, got {self.search_rgb_weight}")
            if self.rgb_weight == 0 and self.search_rgb_weight > 0:
                raise InputError("fit: search_rgb_weight > 0 needs rgb_weight > 0 (without an RGB loss no light or albedo is fitted)")
        from ponymitsuba.losses import IMAGE_LOSS_KINDS

        if self.leg_side_kind not in IMAGE_LOSS_KINDS + LEG_SIDE_COST:
            raise InputError(f"fit: leg_side_kind must be one of {IMAGE_LOSS_KINDS + LEG_SIDE_COST}, got {self.leg_side_kind!r}")
        if self.leg_side_settle not in LEG_SIDE_SETTLES:
            raise InputError(f"fit: leg_side_settle must be one of {LEG_SIDE_SETTLES}, got {self.leg_side_settle!r}")
        if int(self.library_motions) < 1:
            raise InputError(f"fit: library_motions must be >= 1, got {self.library_motions}")
        if int(self.library_phases) < 2:
            raise InputError(f"fit: library_phases must be >= 2, got {self.library_phases}")
        if not 0.0 <= self.library_max_step <= 0.5:
            raise InputError(f"fit: library_max_step must be in [0, 0.5] cycles a frame, got {self.library_max_step}")
        if self.search_faces is not None and int(self.search_faces) < 100:
            raise InputError(f"fit: search_faces must be None or >= 100, got {self.search_faces}")
        for name in ("max_angle_deg", "tail_max_angle_deg"):
            value = getattr(self, name)
            if value is not None and not 0.0 < value < 180.0:
                raise InputError(f"fit: {name} must be in (0, 180), got {value}")
        from ponymitsuba.train.fit.searches import LEG_GRIDS

        if self.leg_grid not in LEG_GRIDS:
            raise InputError(f"fit: leg_grid must be one of {tuple(LEG_GRIDS)}, got {self.leg_grid!r}")
        if self.shading not in SHADINGS:
            raise InputError(f"fit: shading must be one of {SHADINGS}, got {self.shading!r}")
        if self.shading == "pbr":
            self.pbr.validate()
            if not 0.0 <= self.pbr.roughness <= 1.0:
                raise InputError(f"fit: pbr.roughness must be in [0, 1], got {self.pbr.roughness}")
        self.image_loss_settings()

    @property
    def races_whole_fine_stage(self) -> bool:
        """Whether every finalist makes the whole fine stage before the choice (`finish_finalists` with
        `fine_race_steps` 0 or at least `fine_steps`), so that no fine step is left after it."""
        return self.finish_finalists and (self.fine_race_steps <= 0 or self.fine_race_steps >= self.fine_steps)

    @property
    def choice_rgb_weight(self) -> float:
        """The RGB loss's weight in the discrete choices' scores (`search_rgb_weight`, else `rgb_weight`)."""
        return self.rgb_weight if self.search_rgb_weight is None else float(self.search_rgb_weight)

    @property
    def fits_roughness(self) -> bool:
        """Whether the principled BSDF's roughness is a fitted parameter (shading "pbr", bsdf "principled")."""
        return self.shading == "pbr" and self.pbr.bsdf == "principled"

    def calibrated_rgb_weight(self, residual: float) -> float:
        """The RGB loss's weight for a clip whose best candidate's RGB distance is `residual` (`rgb_level`)."""
        if self.rgb_level is None or self.rgb_weight <= 0:
            return self.rgb_weight
        level = self.rgb_level / residual if residual > 0 else math.inf
        return float(max(self.rgb_weight, min(self.rgb_max_weight, level)))

    def image_loss_settings(self):
        """The RGB loss's `losses.ImageLossSettings` (raises `InputError` naming an unknown kind, space or region)."""
        from ponymitsuba.losses import ImageLossSettings

        return ImageLossSettings(kind=self.rgb_kind, space=self.rgb_space, region=self.rgb_region, normalise="region").validate("fit")
