"""`ponymitsuba bench render`: the differentiable renderer on a 10-frame clip.

For the built-in animal (about 5,000 faces) in 10 different poses, at each
resolution: the mask forward pass, mask forward+backward, mask+shading
forward+backward (one pass), and the pure-torch reference rasteriser's
forward+backward measured in the same run. All times are for the whole clip
(medians over repeats, after warm-up); `speedup` = reference / mask_fwd_bwd.

    python -m ponymitsuba.bench.render --json
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time

import torch

CLIP_FRAMES = 10


def _clip(seed: int = 0):
    """Posed vertices [10, V, 3], faces, cameras [10, 4, 4], lights, albedo of the built-in animal."""
    from ponymitsuba.instance import builtin_instance
    from ponymitsuba.render import Lights
    from ponymitsuba.rig.rotations import constrain_articulation
    from ponymitsuba.scenes.camera import Camera

    generator = torch.Generator().manual_seed(seed)
    instance = builtin_instance(seed, skinning="public")
    raw = torch.randn(CLIP_FRAMES, instance.skeleton.num_bones, 3, generator=generator) * 8.0
    rotations = constrain_articulation(raw)
    root = torch.zeros(CLIP_FRAMES, 3)
    root[:, 1] = torch.linspace(1.2, 2.0, CLIP_FRAMES)  # the animal turns a little over the clip
    vertices = instance.pose(rotations, root, torch.zeros(CLIP_FRAMES, 3)).detach().float()
    cameras = torch.tensor(Camera.orbit(0.0, 10.0).world_to_camera, dtype=torch.float32).expand(CLIP_FRAMES, 4, 4).contiguous()
    lights = Lights(torch.tensor([0.4, 0.8, 0.5]).expand(CLIP_FRAMES, 3), torch.full((CLIP_FRAMES,), 0.3), torch.full((CLIP_FRAMES,), 0.7))
    albedo = (0.4 + 0.2 * torch.rand(vertices.shape[1], 3, generator=generator)).expand(CLIP_FRAMES, -1, -1).contiguous()
    return vertices, torch.as_tensor(instance.mesh.faces), cameras, lights, albedo


def _median_ms(fn, repeats: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def run(resolutions=(64, 128, 256), repeats: int = 5, reference_repeats: int = 2, progress=None) -> dict:
    from ponymitsuba.render import RenderSettings, render
    from ponymitsuba.render.reference import soft_silhouette

    vertices, faces, cameras, lights, albedo = _clip()
    target = torch.zeros(CLIP_FRAMES, 1, 1)  # any target: only the cost matters here
    results = []
    for res in resolutions:
        mask = RenderSettings(width=res, height=res, mode="mask")
        shading = RenderSettings(width=res, height=res, mode="shading")

        def mask_fwd():
            with torch.no_grad():
                render(vertices, faces, cameras, settings=mask)

        def mask_fwd_bwd():
            v = vertices.clone().requires_grad_()
            ((render(v, faces, cameras, settings=mask)[..., 3] - target) ** 2).mean().backward()

        def mask_shading_fwd_bwd():
            v = vertices.clone().requires_grad_()
            a = albedo.clone().requires_grad_()
            image = render(v, faces, cameras, lights, a, shading)
            (10.0 * ((image[..., 3] - target) ** 2).mean() + (image[..., :3] - 0.5).abs().mean()).backward()

        def reference_fwd_bwd():
            # Frame by frame, as the loss is a sum over frames: the same
            # gradient, with one frame's autograd graph alive at a time.
            v = vertices.clone().requires_grad_()
            for b in range(CLIP_FRAMES):
                mask = soft_silhouette(v[b : b + 1], faces, cameras[b : b + 1], res, res)
                (((mask - target[b]) ** 2).mean() / CLIP_FRAMES).backward()

        row = {"res": res, "frames": CLIP_FRAMES, "faces": int(faces.shape[0])}
        row["mask_fwd_ms"] = _median_ms(mask_fwd, repeats, 2)
        row["mask_fwd_bwd_ms"] = _median_ms(mask_fwd_bwd, repeats, 2)
        row["mask_shading_fwd_bwd_ms"] = _median_ms(mask_shading_fwd_bwd, repeats, 2)
        row["reference_fwd_bwd_ms"] = _median_ms(reference_fwd_bwd, reference_repeats, 1)
        row["speedup"] = row["reference_fwd_bwd_ms"] / row["mask_fwd_bwd_ms"]
        results.append(row)
        if progress:
            progress(row)
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kilobytes on Linux
    return {"results": results, "peak_rss_mb": peak_kb / 1024.0}


def _print_table(report: dict) -> None:
    print(f"{'res':>5} {'frames':>6} {'faces':>6} {'mask fwd':>10} {'mask f+b':>10} {'mask+shade f+b':>15} {'reference f+b':>14} {'speedup':>8}")
    for row in report["results"]:
        print(f"{row['res']:>5} {row['frames']:>6} {row['faces']:>6} {row['mask_fwd_ms']:>8.1f}ms {row['mask_fwd_bwd_ms']:>8.1f}ms "
              f"{row['mask_shading_fwd_bwd_ms']:>13.1f}ms {row['reference_fwd_bwd_ms']:>12.1f}ms {row['speedup']:>7.1f}x")
    print(f"peak RSS {report['peak_rss_mb']:.0f} MB (times for the whole {CLIP_FRAMES}-frame clip, medians)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--res", type=int, nargs="+", default=[64, 128, 256], help="resolutions (default 64 128 256)")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats per measurement (median)")
    parser.add_argument("--reference-repeats", type=int, default=2, help="timed repeats of the slow torch reference")


def main(args: argparse.Namespace) -> int:
    def progress(row):
        if not args.json:
            print(f"  {row['res']} px done", file=sys.stderr)

    report = run(tuple(args.res), args.repeats, args.reference_repeats, progress)
    if args.json:
        print(json.dumps(report))
    else:
        _print_table(report)
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m ponymitsuba.bench.render", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
