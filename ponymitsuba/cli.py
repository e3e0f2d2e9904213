"""The `ponymitsuba` command: parse arguments, call the library, print.

Subcommands:
    ponymitsuba demo [--out DIR]            built-in animal -> rig -> pose -> one Mitsuba frame
    ponymitsuba mesh clean IN OUT           clean a mesh with pymeshlab, print the report
    ponymitsuba mesh rig IN OUT             clean + rig; writes mesh, skeleton + weights, picture
    ponymitsuba render turntable [MESH] --out DIR   N views: EXR (RGBA, depth, normals), PNG, masks, transforms.json
    ponymitsuba render video --out DIR      one articulated clip (gait, motion file or mesh sequence) + ground truth
    ponymitsuba render dataset --out DIR    a training set of clips (--clips N --frames T)
    ponymitsuba fit --data CLIP --out DIR   fit one clip (pose, articulation, light, albedo) through the Mitsuba losses
    ponymitsuba train --config NAME --data DIR --out RUN   train a stage (resume, TensorBoard, torchrun)
    ponymitsuba bench render [--json]       renderer benchmark (ratios against a baseline in the same run)
    ponymitsuba generate --run RUN --out DIR  new motions from a stage-2 run (--motions N --frames T)
    ponymitsuba evaluate --run RUN --data DIR a stage-2 run: reconstruction, MCD, baselines, diversity, skating
    ponymitsuba ablate --init RUN --data DIR  the supp's Table 1-3 ablations (--preset quick)
    ponymitsuba bench train [--json]        stage-1 training step: seconds per step, peak RSS, Mitsuba's share
    ponymitsuba bench shading [--out DIR]   image losses x colour spaces x light models: recovery, convergence, gradient noise and bias
    ponymitsuba export SOURCE --out F.glb   a generated or fitted motion on its animal as a rigged, animated glTF binary
    ponymitsuba export --mesh MESH --motion M --out F.glb   ... on your own mesh (its vertex order kept)
"""

from __future__ import annotations

import argparse
import sys

from ponymitsuba.errors import PonymitsubaError


def _add_clean_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--up", default="+y", help="the input's up axis, e.g. +z (default +y)")
    parser.add_argument("--forward", default="+z", help="the input's head direction, e.g. -x (default +z)")
    parser.add_argument("--target-faces", type=int, default=None, help="decimate (or remesh) to about this many faces")
    parser.add_argument("--remesh", action="store_true", help="isotropic remeshing instead of decimation")
    parser.add_argument("--close-holes", type=int, default=30, metavar="EDGES", help="fill holes of at most this many edges (0: off)")
    parser.add_argument("--keep-largest", action="store_true", help="keep only the largest connected component")
    parser.add_argument("--no-normalise", action="store_true", help="keep the input's frame and scale")


def _add_job_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shard", default=None, metavar="I/N", help="render part I of N (items i with i %% N == I)")
    parser.add_argument("--workers", type=int, default=1, help="processes (Python multiprocessing)")
    parser.add_argument("--overwrite", action="store_true", help="replace another job's files in --out")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ponymitsuba", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="the main job end to end: data, stage 1, stage 2, evaluation, a fit, generation, "
                          "export and DIR/report.html (re-run: resumes; --smoke: one rendered frame)")
    demo.add_argument("--out", default="out", help="output folder (default out/)")
    demo.add_argument("--preset", default="quick", help="quick (under 30 minutes on 2 cores) or full")
    demo.add_argument("--only", default=None, metavar="PHASE[,PHASE]", help="run only these phases (animal, dataset, stage1, "
                      "stage2, evaluate, fit, generate, export, report); those before must be done")
    demo.add_argument("--overwrite", action="store_true", help="delete an earlier demo in --out and start again")
    demo.add_argument("--quiet", action="store_true", help="no progress bars")
    demo.add_argument("--smoke", action="store_true", help="only build, rig, pose and render one frame of the built-in animal")
    demo.add_argument("--seed", type=int, default=0, help="--smoke: seed of the built-in animal")
    demo.add_argument("--resolution", type=int, default=256, help="--smoke: image size")
    demo.add_argument("--spp", type=int, default=64, help="--smoke: samples per pixel")
    demo.set_defaults(func=_run_demo)

    render = sub.add_parser("render", help="render datasets").add_subparsers(dest="render_command", required=True)
    turntable = render.add_parser("turntable", help="N views of one animal on an orbit (EXR + PNG + masks + transforms.json)")
    turntable.add_argument("mesh", nargs="?", default=None, help="mesh file (default: the built-in animal)")
    turntable.add_argument("--out", required=True, help="output folder")
    turntable.add_argument("--builtin-seed", type=int, default=0, help="seed of the built-in animal when no mesh is given")
    turntable.add_argument("--up", default="+y", help="the mesh's up axis")
    turntable.add_argument("--forward", default="+z", help="the mesh's head direction")
    turntable.add_argument("--pose", default=None, help="motion JSON (bone rotations per frame); one frame is used")
    turntable.add_argument("--pose-frame", type=int, default=0)
    turntable.add_argument("--views", type=int, default=12, help="azimuth steps per elevation (default 12)")
    turntable.add_argument("--elevations", type=float, nargs="+", default=[15.0], help="elevations in degrees (default 15)")
    turntable.add_argument("--radius", type=float, default=10.0)
    turntable.add_argument("--fov", type=float, default=25.0, help="horizontal field of view, degrees")
    turntable.add_argument("--resolution", type=int, default=256)
    turntable.add_argument("--spp", type=int, default=64)
    turntable.add_argument("--integrator", choices=("shading", "path"), default="shading", help="fast Lambertian, or path traced (Mitsuba prb_projective)")
    turntable.add_argument("--light", type=float, nargs=3, default=[0.4, 0.8, 0.5], metavar=("X", "Y", "Z"), help="direction towards the light")
    turntable.add_argument("--ambient", type=float, default=0.3)
    turntable.add_argument("--diffuse", type=float, default=0.7)
    turntable.add_argument("--envmap", default=None, help="EXR/HDR environment map (path integrator)")
    turntable.add_argument("--albedo", type=float, nargs=3, default=[0.55, 0.4, 0.28])
    turntable.add_argument("--background", type=float, nargs=3, default=None, help="linear RGB behind the animal in the PNGs (default transparent)")
    turntable.add_argument("--seed", type=int, default=0)
    _add_job_options(turntable)
    turntable.set_defaults(func=_run_turntable)

    video = render.add_parser("video", help="one articulated clip in the SPEC video layout, with ground truth")
    video.add_argument("--out", required=True, help="clip folder")
    video.add_argument("--source", choices=("gait", "motion", "mesh_sequence"), default="gait")
    video.add_argument("--gait", default="random", help="walk, trot, gallop, eat, jump, idle or random")
    video.add_argument("--motion", default=None, help="motion JSON (source motion)")
    video.add_argument("--sequence", default=None, help="npz mesh sequence with vertices (T, V, 3) and faces (source mesh_sequence)")
    video.add_argument("--start", type=int, default=0, help="first frame of the motion or sequence")
    video.add_argument("--mesh", default=None, help="mesh file or builtin[:SEED] to animate (default: the built-in animal, proportions from the seed)")
    video.add_argument("--frames", type=int, default=10)
    video.add_argument("--resolution", type=int, default=256)
    video.add_argument("--spp", type=int, default=16)
    video.add_argument("--seed", type=int, default=0, help="draws camera, light, albedo, background, proportions, gait parameters")
    video.add_argument("--background", choices=("random", "flat", "gradient", "image"), default="random")
    video.add_argument("--background-images", default=None, help="folder of background images")
    video.add_argument("--shard", default=None, metavar="I/N", help="render frames t with t %% N == I")
    video.add_argument("--overwrite", action="store_true", help="replace another job's files in --out")
    video.add_argument("--quiet", action="store_true", help="no progress bar")
    video.set_defaults(func=_run_video)

    dataset = render.add_parser("dataset", help="a training set of clips of the built-in animal (the main job's default data)")
    dataset.add_argument("--out", required=True)
    dataset.add_argument("--clips", type=int, default=40)
    dataset.add_argument("--frames", type=int, default=10)
    dataset.add_argument("--resolution", type=int, default=128)
    dataset.add_argument("--spp", type=int, default=8)
    dataset.add_argument("--seed", type=int, default=0)
    dataset.add_argument("--gait", default="cycle", help="cycle (through the gait library), random, or one gait")
    dataset.add_argument("--background-images", default=None)
    dataset.add_argument("--mesh", default=None, help="one animal for every clip: builtin[:SEED] or a mesh file (default: the built-in animal, proportions drawn per clip)")
    _add_job_options(dataset)
    dataset.set_defaults(func=_run_dataset)

    fit = sub.add_parser("fit", help="fit one clip (frames + masks) through the Mitsuba mask, inverse-DT and shading losses")
    fit.add_argument("--data", required=True, help="clip folder (SPEC/public layout or DAVIS)")
    fit.add_argument("--mesh", default="builtin:0", help="instance mesh (cleaned and rigged here), or builtin[:SEED] whose proportions are fitted too (default builtin:0)")
    fit.add_argument("--out", required=True, help="output folder: poses.json, meshes/, overlays/ + overlays.mp4, metrics.json")
    fit.add_argument("--resolution", type=int, default=128, help="crop size of the fine stage (the coarse stages use half)")
    fit.add_argument("--frames", type=int, default=None, help="fit only the first N frames")
    fit.add_argument("--frame-fov", type=float, default=25.0, help="horizontal field of view of the original frames, degrees (default 25)")
    fit.add_argument("--mask-only", action="store_true", help="no RGB loss (no light or albedo): masks only")
    fit.add_argument("--no-rig-refinement", action="store_true")
    fit.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any FitConfig field, e.g. --set fine_steps=200 (repeatable)")
    fit.add_argument("--quiet", action="store_true")
    fit.set_defaults(func=_run_fit)

    train = sub.add_parser("train", help="train a stage (checkpoints, --resume, TensorBoard; works under torchrun)")
    train.add_argument("--config", default=None, help="a preset name (e.g. toy) or a saved config.json / run folder (default with --resume: RUN/config.json)")
    train.add_argument("--data", default=None, help="the stage's data folder (the toy stage needs none)")
    train.add_argument("--out", default=None, help="run folder: config.json, losses.jsonl, tensorboard/, checkpoints/")
    train.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a setting, e.g. --set trainer.steps=2 (repeatable; VALUE is JSON, else a string)")
    train.add_argument("--init", default=None, metavar="STAGE1_RUN", help="stage 2: the stage-1 run (folder or checkpoint) to freeze and read (= --set init=PATH)")
    train.add_argument("--resume", action="store_true", help="continue the run in --out from its newest checkpoint (only trainer.steps may change)")
    train.add_argument("--overwrite", action="store_true", help="delete the run in --out and start again")
    train.add_argument("--quiet", action="store_true", help="no progress bar")
    train.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and exit")
    train.set_defaults(func=_run_train)

    gen = sub.add_parser("generate", help="new motions from a stage-2 run: motions.json, posed meshes, an MP4 per motion")
    gen.add_argument("--run", required=True, help="the stage-2 run folder")
    gen.add_argument("--out", required=True, help="output folder")
    source = gen.add_mutually_exclusive_group()
    source.add_argument("--image", default=None, help="take shape, texture and viewpoint from this image (needs its animal mask)")
    source.add_argument("--clip", default=None, help="... from one frame of this clip folder (SPEC or DAVIS layout)")
    source.add_argument("--mesh", default=None, help="animate this mesh (rigged by the heuristic, written in its own vertex order)")
    gen.add_argument("--mask", default=None, help="the animal mask of --image (default: IMG's _mask.png twin)")
    gen.add_argument("--frame", type=int, default=None, help="the frame number of --clip (default: its first)")
    gen.add_argument("--motions", type=int, default=4, help="how many motions (default 4)")
    gen.add_argument("--frames", type=int, default=None, help="frames per motion (default K; longer ones are chained, supp 1.1)")
    gen.add_argument("--scale", type=float, default=None, help="z ~ N(0, I) x scale (default: the run's model.sample_scale, 1.5)")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--resolution", type=int, default=256, help="MP4 size in pixels")
    gen.add_argument("--spp", type=int, default=16, help="samples per pixel of the MP4 frames")
    gen.add_argument("--quiet", action="store_true", help="no progress bar")
    gen.set_defaults(func=_run_generate)

    export = sub.add_parser("export", help="rigged, animated glTF 2.0 binary (.glb) of a generated or fitted motion (docs/export.md)")
    export.add_argument("source", nargs="?", default=None, help="a generate output (folder or motions.json) or a fit output (folder or poses.json)")
    export.add_argument("--mesh", default=None, help="animate this mesh instead (a file, or builtin[:SEED]); needs --motion")
    export.add_argument("--motion", default=None, help="the motion for --mesh: motions.json, poses.json (or their folders) or a gait motion file")
    export.add_argument("--out", required=True, help="the .glb file to write")
    export.add_argument("--fps", type=float, default=None, help="frames per second of the animation (default: the motion's, else 10)")
    export.add_argument("--influences", type=int, default=4, help="joint influences per vertex, a multiple of 4 (default 4; three.js reads 4)")
    export.add_argument("--viewer", action="store_true", help="also write viewer.html beside the .glb (three.js, works offline)")
    export.set_defaults(func=_run_export)

    evaluate = sub.add_parser("evaluate", help="a stage-2 run on held-out clips: reconstruction, MCD, baselines, diversity, foot skating")
    evaluate.add_argument("--run", required=True, help="the stage-2 run folder")
    evaluate.add_argument("--data", required=True, help="the clips (the run's held-out split: the last data.heldout_clips folders)")
    evaluate.add_argument("--samples", type=int, default=64, help="generated motions compared (default 64)")
    evaluate.add_argument("--seed", type=int, default=0)
    evaluate.add_argument("--json", action="store_true", help="one JSON object on the last line of stdout")
    evaluate.add_argument("--quiet", action="store_true", help="no progress bar")
    evaluate.set_defaults(func=_run_evaluate)

    ablate = sub.add_parser("ablate", help="train and evaluate the supp's Table 1-3 variants from one stage-1 run; markdown + JSON tables")
    ablate.add_argument("--preset", default="quick", help="quick (CPU, under an hour) or full")
    ablate.add_argument("--init", required=True, metavar="STAGE1_RUN", help="the stage-1 run every variant starts from")
    ablate.add_argument("--data", required=True, help="the clips (Tables 1 and 3; the run's held-out split)")
    ablate.add_argument("--long-data", default=None, help="clips of >= 50 frames for Table 2 (default: rendered into OUT/long_data)")
    ablate.add_argument("--out", default="out/ablation", help="output folder: one run per row, ablation.md, ablation.json")
    ablate.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a stage-2 override for every row (repeatable)")
    ablate.add_argument("--quiet", action="store_true", help="no progress bars")
    ablate.set_defaults(func=_run_ablate)

    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="bench_command", required=True)
    from ponymitsuba.bench import render as bench_render

    render_bench = bench.add_parser("render", help="differentiable renderer vs the torch reference on a 10-frame clip")
    bench_render.add_arguments(render_bench)
    render_bench.set_defaults(func=bench_render.main)
    from ponymitsuba.bench import train as bench_train

    train_bench = bench.add_parser("train", help="stage-1 quick preset: seconds per step, peak RSS, Mitsuba's share (1 clip x 10 frames, 128 px)")
    bench_train.add_arguments(train_bench)
    train_bench.set_defaults(func=bench_train.main)
    from ponymitsuba.bench import shading as bench_shading

    shading_bench = bench.add_parser("shading", help="image losses x colour spaces x light models on a rendered clip: recovery from "
                                     "perturbed starts, steps to converge, gradient noise and bias (docs/losses.md)")
    bench_shading.add_arguments(shading_bench)
    shading_bench.set_defaults(func=bench_shading.main)
    from ponymitsuba.bench import fit as bench_fit

    fit_bench = bench.add_parser("fit", help="fit on many rendered clips with ground truth (horse gallop from other starts and cameras, the "
                                 "built-in animal in each gait): mask IoU, PCK@0.1 all and visible, leg-swap rate, seconds per phase")
    bench_fit.add_arguments(fit_bench)
    fit_bench.set_defaults(func=bench_fit.main)

    mesh = sub.add_parser("mesh", help="instance mesh tools").add_subparsers(dest="mesh_command", required=True)
    clean = mesh.add_parser("clean", help="clean a mesh and print what changed")
    clean.add_argument("input")
    clean.add_argument("output")
    clean.add_argument("--json", action="store_true", help="print the report as JSON")
    _add_clean_options(clean)
    clean.set_defaults(func=_run_mesh_clean)

    rig = mesh.add_parser("rig", help="clean and rig a mesh (the built-in animal if IN is 'builtin')")
    rig.add_argument("input", help="mesh file, or 'builtin[:SEED]' for the procedural animal")
    rig.add_argument("output", help="output folder")
    rig.add_argument("--skinning", choices=("supp", "public"), default="supp", help="skinning weights: supp Eq. 2 (default) or the public code's")
    _add_clean_options(rig)
    rig.set_defaults(func=_run_mesh_rig)
    return parser


def _clean_options(args):
    from ponymitsuba.mesh.clean import CleanOptions

    return CleanOptions(
        close_holes_max_edges=args.close_holes,
        target_faces=args.target_faces,
        remesh=args.remesh,
        keep_largest_component=args.keep_largest,
    )


def _run_mesh_clean(args) -> int:
    import json

    from ponymitsuba.instance import prepare_instance
    from ponymitsuba.mesh.io import save_mesh

    instance = prepare_instance(args.input, _clean_options(args), up=args.up, forward=args.forward, normalise=not args.no_normalise)
    save_mesh(args.output, instance.mesh)
    if args.json:
        print(json.dumps(instance.clean.report.to_dict(), indent=2))
    else:
        print(instance.clean.report.to_text())
        print(f"wrote {args.output}")
    return 0


def _run_mesh_rig(args) -> int:
    from ponymitsuba.instance import describe_skeleton, prepare_instance, write_rig

    instance = prepare_instance(args.input, _clean_options(args), up=args.up, forward=args.forward, normalise=not args.no_normalise, skinning=args.skinning)
    paths = write_rig(instance, args.output)
    print(instance.clean.report.to_text())
    print(describe_skeleton(instance.skeleton))
    for path in paths:
        print(f"wrote {path}")
    return 0


def _run_turntable(args) -> int:
    from ponymitsuba.dataset.jobs import Shard
    from ponymitsuba.dataset.turntable import TurntableConfig, run_turntable

    cfg = TurntableConfig(
        mesh=args.mesh, builtin_seed=args.builtin_seed, up=args.up, forward=args.forward, pose=args.pose, pose_frame=args.pose_frame,
        azimuth_steps=args.views, elevations=list(args.elevations), radius=args.radius, fov_deg=args.fov, resolution=args.resolution,
        spp=args.spp, integrator=args.integrator, light_direction=list(args.light), ambient=args.ambient, diffuse=args.diffuse,
        envmap=args.envmap, albedo=list(args.albedo), background=None if args.background is None else list(args.background), seed=args.seed,
    )
    summary = run_turntable(cfg, args.out, Shard.parse(args.shard), args.workers, args.overwrite, show_progress=not args.quiet)
    rate = summary["rendered"] / summary["seconds"] if summary["seconds"] > 0 and summary["rendered"] else 0.0
    print(f"turntable: rendered {summary['rendered']} view(s), {summary['skipped']} already done, {rate:.2f} frames/s -> {args.out}")
    return 0


def _run_video(args) -> int:
    from ponymitsuba.dataset.jobs import Shard
    from ponymitsuba.dataset.video import VideoConfig, run_video

    cfg = VideoConfig(source=args.source, gait=args.gait, motion=args.motion, sequence=args.sequence, start=args.start, mesh=args.mesh,
                      frames=args.frames, resolution=args.resolution, spp=args.spp, seed=args.seed, background=args.background,
                      background_images=args.background_images)
    summary = run_video(cfg, args.out, Shard.parse(args.shard), overwrite=args.overwrite, show_progress=not args.quiet)
    rate = summary["rendered"] / summary["seconds"] if summary["rendered"] and summary["seconds"] > 0 else 0.0
    print(f"video: rendered {summary['rendered']} frame(s), {summary['skipped']} already done, {rate:.2f} frames/s -> {args.out}")
    return 0


def _run_dataset(args) -> int:
    from ponymitsuba.dataset.jobs import Shard
    from ponymitsuba.dataset.video import DatasetConfig, run_dataset

    cfg = DatasetConfig(clips=args.clips, frames=args.frames, resolution=args.resolution, spp=args.spp, seed=args.seed, gait=args.gait, background_images=args.background_images, mesh=args.mesh)
    summary = run_dataset(cfg, args.out, Shard.parse(args.shard), args.workers, args.overwrite, show_progress=not args.quiet)
    rate = summary["rendered"] * cfg.frames / summary["seconds"] if summary["rendered"] and summary["seconds"] > 0 else 0.0
    print(f"dataset: rendered {summary['rendered']} clip(s), {summary['skipped']} already done, {rate:.2f} frames/s -> {args.out}")
    return 0


def _run_fit(args) -> int:
    from ponymitsuba.config import apply_overrides
    from ponymitsuba.train.fit import FitConfig, fit_clip

    cfg = FitConfig(resolution=args.resolution, coarse_resolution=max(16, args.resolution // 2), frames=args.frames,
                    frame_fov_deg=args.frame_fov, rgb_weight=0.0 if args.mask_only else FitConfig.rgb_weight,
                    refine_rig=not args.no_rig_refinement)
    cfg = apply_overrides(cfg, args.set)
    metrics = fit_clip(args.data, args.mesh, args.out, cfg, show_progress=not args.quiet)
    scored = metrics.get("from_files")
    extra = f"; from the written files: mask IoU {scored['mask_iou']:.3f}, PCK@0.1 {scored['pck@0.1']:.3f}" if scored and "pck@0.1" in scored else ""
    print(f"fit: mask IoU {metrics['mask_iou']:.3f} over {metrics['frames']} frames in {metrics['seconds']:.0f} s{extra} -> {args.out}")
    return 0


def _run_train(args) -> int:
    import signal
    from pathlib import Path

    from ponymitsuba.config import apply_overrides, config_to_json, load_config
    from ponymitsuba.errors import InputError

    spec = args.config
    if spec is None:
        if not (args.resume and args.out):
            raise InputError("--config is required: a preset name (e.g. toy) or a config.json")
        spec = Path(args.out) / "config.json"
    config = load_config(spec)
    if args.init is not None:
        if not hasattr(config, "init"):
            raise InputError(f"--init: the {config.stage} stage does not start from another run (stage 2 does)")
        config = apply_overrides(config, [f"init={Path(args.init).resolve()}"])
    config = apply_overrides(config, args.set)
    if args.print_config:
        print(config_to_json(config), end="")
        return 0
    if not args.out:
        raise InputError("--out RUN is required (the run folder)")
    from ponymitsuba.train.trainer import train

    summary = train(config, args.data, args.out, resume=args.resume, show_progress=not args.quiet, overwrite=args.overwrite)
    if summary["rank"] != 0:
        return 0
    if summary["interrupted"]:
        data = f" --data {args.data}" if args.data else ""
        print(f"train: stopped by {summary['interrupted']} after step {summary['final_step']}; checkpoint {summary['checkpoint']}\n"
              f"train: resume with: ponymitsuba train --out {args.out}{data} --resume   (under torchrun: the same torchrun command)",
              file=sys.stderr)
        number = getattr(signal, str(summary["interrupted"]), signal.SIGTERM)
        return 128 + int(number)
    metrics = ", ".join(f"{k} {v:.4g}" for k, v in summary["eval"].items())
    loss = "n/a" if summary["final_loss"] is None else f"{summary['final_loss']:.4g}"
    print(f"train: {summary['stage']} steps {summary['start_step']} -> {summary['final_step']}, final loss {loss}"
          f"{', eval ' + metrics if metrics else ''}, {summary['steps_per_second']:.1f} steps/s, "
          f"{summary['world_size']} process(es) -> {args.out}")
    return 0


def _run_generate(args) -> int:
    from ponymitsuba.train.generate import generate

    path = generate(args.run, args.out, image=args.image, mask=args.mask, clip=args.clip, frame=args.frame, mesh=args.mesh,
                    motions=args.motions, frames=args.frames, scale=args.scale, seed=args.seed, resolution=args.resolution,
                    spp=args.spp, show_progress=not args.quiet)
    print(f"generate: wrote {path} (meshes/ and one MP4 per motion beside it)")
    return 0


def _run_export(args) -> int:
    from ponymitsuba.train.export import export_glb

    summary = export_glb(args.source, args.out, mesh=args.mesh, motion=args.motion, fps=args.fps, influences=args.influences)
    frames = ", ".join(f"{name} ({count} frames)" for name, count in zip(summary["motions"], summary["frames"]))
    print(f"export: wrote {summary['path']}: {summary['vertices']} vertices of {summary['mesh']}, animations {frames}")
    if args.viewer:
        from pathlib import Path

        from ponymitsuba.viewer import write_viewer

        page = write_viewer([args.out], Path(args.out).parent)
        print(f"export: wrote {page}")
    return 0


def _run_evaluate(args) -> int:
    import json

    from ponymitsuba.train.evaluate import evaluate_run, format_report

    report = evaluate_run(args.run, args.data, samples=args.samples, seed=args.seed, show_progress=not args.quiet)
    print(format_report(report))
    if args.json:
        print(json.dumps(report))
    return 0


def _run_ablate(args) -> int:
    import dataclasses

    from ponymitsuba.errors import InputError
    from ponymitsuba.train.ablate import ABLATION_PRESETS, format_tables, run_ablation

    if args.preset not in ABLATION_PRESETS:
        raise InputError(f"unknown ablation preset {args.preset!r}; presets: {', '.join(ABLATION_PRESETS)}")
    preset = dataclasses.replace(ABLATION_PRESETS[args.preset], overrides=tuple(args.set))
    report = run_ablation(args.init, args.data, args.out, preset, long_data=args.long_data, show_progress=not args.quiet)
    print(format_tables(report["tables"]), end="")
    print(f"ablate: {report['seconds']:.0f} s -> {args.out}/ablation.md, ablation.json")
    return 0


def _run_demo(args) -> int:
    if args.smoke:
        from ponymitsuba.demo import run_demo

        for path in run_demo(args.out, seed=args.seed, resolution=args.resolution, spp=args.spp):
            print(f"wrote {path}")
        return 0
    from ponymitsuba.train.demo import format_summary, run_main_demo

    only = None if args.only is None else tuple(p.strip() for p in args.only.split(",") if p.strip())
    summary = run_main_demo(args.out, args.preset, overwrite=args.overwrite, only=only, show_progress=not args.quiet)
    print(format_summary(summary))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except PonymitsubaError as exc:
        print(f"ponymitsuba: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ponymitsuba: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
