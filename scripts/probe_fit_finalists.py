"""Probe: does the fit's loss rank its finalists, and does a settled exchange tell a leg pair's side?

Fits one clip of `bench fit` at the defaults (or `--set KEY=VALUE`) and writes, beside the winner,
every finalist as it stood when the race scored it (`OUT/finalist<k>`), each scored against the
clip's truth (mask IoU, visible PCK@0.1, the frames with a pair on its mirror side). Then, on the
winner: per leg pair, a copy with the pair exchanged in every frame (`mirrored_legs`) and the
winner itself each make `--settle` Adam steps on that pair's bones alone (`lr` times
`articulation_lr_scale`), and each frame's whole search cost (`frame_costs`) of the two is printed
beside the frames the truth has on the wrong side. Usage:

    PYTHONPATH=. .venv/bin/python scripts/probe_fit_finalists.py --cache out/bench-fit-clips --out out/probe trot
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

import torch

from ponymitsuba.bench.fit import FitBenchConfig, bench_clip, clip_scores, render_bench_clip
from ponymitsuba.config import apply_overrides
from ponymitsuba.dataset.jobs import progress_bar
from train.fit import schedule
from train.fit.config import FitConfig
from train.fit.objective import clip_loss, frame_costs
from train.fit.outputs import write_outputs
from train.fit.searches import LEG_PAIRS, mirrored_legs, pair_bones


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", required=True, help="the `bench fit --cache` folder (the clip is rendered there if missing)")
    parser.add_argument("--out", required=True, help="folder of the winner, the finalists and finalists.json")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a FitConfig field (as `fit --set`)")
    parser.add_argument("--settle", default="0,20,40", help="the settling steps to compare the sides after (comma-separated)")
    parser.add_argument("clip", help="a `bench fit` clip name")
    args = parser.parse_args()
    out = Path(args.out)
    cfg = apply_overrides(FitConfig(), args.set)
    clip_dir, mesh = render_bench_clip(bench_clip(args.clip), FitBenchConfig(), Path(args.cache))

    scored = []  # (ctx, loss, model copy) of every `score` call: the finalists' after the race, then the winner's restart score
    plain_score = schedule.score

    def keeping_score(ctx, model, seed):
        loss = plain_score(ctx, model, seed)
        scored.append((ctx, loss, copy.deepcopy(model)))
        return loss

    schedule.score = keeping_score
    metrics = schedule.fit_clip(clip_dir, mesh, out / "winner", cfg, show_progress=False)
    schedule.score = plain_score
    inputs = schedule.fit_inputs(clip_dir, mesh, cfg)
    finalists = metrics["search"]["finalists"]
    rows = []
    for k, (ctx, loss, model) in enumerate(scored[: len(finalists)]):
        with torch.no_grad():
            _, image = clip_loss(ctx, model, ctx.fine, True, ctx.shade, 0)
        folder = out / f"finalist{k}"
        write_outputs(folder, clip_dir, ctx, inputs.sequence, inputs.indices, inputs.frames, model, image, 0.0, metrics["search"])
        row = clip_scores(folder, clip_dir)
        rows.append({"finalist": k, "loss_after_race": loss, "mask_iou": row["mask_iou"], "pck_visible": row["pck_visible"], "pair_swaps": row["pair_swaps"]})
        print(json.dumps(rows[-1]), flush=True)
    winner = clip_scores(out / "winner", clip_dir)
    print(json.dumps({"winner": metrics["search"]["finalist"], "pck_visible": winner["pck_visible"], "pair_swaps": winner["pair_swaps"]}), flush=True)

    ctx, _, model = scored[-1]  # the winner as written
    sides = []
    with progress_bar(1, "settle", disable=True, unit="step") as bar:
        steps = schedule.Optimiser(ctx, bar)
        for pair in LEG_PAIRS:
            for count in (int(s) for s in args.settle.split(",")):
                own, other = copy.deepcopy(model), copy.deepcopy(model)
                with torch.no_grad():
                    other.articulation.copy_(mirrored_legs(model.articulation.detach(), (pair,)))
                for settled in (own, other):
                    steps.settle_bones(settled, pair_bones(pair), count)
                with torch.no_grad():
                    costs = [frame_costs(ctx, m, ctx.fine, 777, m.articulation.detach()[None], spp=16)[0] for m in (own, other)]
                gain = costs[0] - costs[1]  # [T] > 0: the exchanged side costs less
                sides.append({"pair": pair, "settle_steps": count, "truth_wrong": winner["pair_swaps"][pair],
                              "prefers_exchange": "".join("1" if g > 0 else "0" for g in gain.tolist()), "gain": [round(g, 4) for g in gain.tolist()]})
                print(json.dumps(sides[-1]), flush=True)
    (out / "finalists.json").write_text(json.dumps({"clip": args.clip, "set": args.set, "finalists": rows, "winner": metrics["search"]["finalist"],
                                                    "winner_pck_visible": winner["pck_visible"], "sides": sides}, indent=1))


if __name__ == "__main__":
    main()
