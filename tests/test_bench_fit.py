"""`ponymitsuba bench fit`: a smoke run on one tiny clip (2 frames, minimal steps)."""

import json

import pytest

from ponymitsuba.bench import fit as bench_fit
from ponymitsuba.errors import InputError

TINY_FIT = ("resolution=32", "coarse_resolution=32", "hypotheses=1", "hypothesis_steps=1", "candidates=0", "coarse_steps=2", "fine_steps=1",
            "pose_library=false", "bone_search=false", "leg_swaps=false", "tail_root_search=false", "propagate_reach=0")


def test_bench_fit_smoke(tmp_path, capsys):
    import argparse

    parser = argparse.ArgumentParser()
    bench_fit.add_arguments(parser)
    args = parser.parse_args(["--clips", "walk", "--frames", "2", "--resolution", "64", "--spp", "2", "--out", str(tmp_path / "out"),
                              "--cache", str(tmp_path / "cache"), "--json", *(x for pair in TINY_FIT for x in ("--set", pair))])
    assert bench_fit.main(args) == 0
    report = json.loads(capsys.readouterr().out)
    (row,) = report["rows"]
    assert row["clip"] == "walk" and row["gait"] == "walk"
    for key in ("mask_iou", "pck_all", "pck_visible", "leg_swap_rate"):
        assert 0.0 <= row[key] <= 1.0, (key, row)
    assert {"headings", "coarse", "fine"} <= row["phase_seconds"].keys()
    assert set(row["pair_swaps"]) == {"front", "back"} and all(len(v) == 2 and set(v) <= {"0", "1"} for v in row["pair_swaps"].values())
    assert set(bench_fit.SUMMARISED) - {"pck_tail"} <= set(report["summary"]) <= set(bench_fit.SUMMARISED)  # the tail may be hidden in 2 frames
    assert report["summary"]["mask_iou"]["min"] == row["mask_iou"]
    assert report["fit_config"]["coarse_steps"] == 2
    table = (tmp_path / "out" / "fit_bench.md").read_text()
    assert "| walk |" in table and "**mean**" in table
    assert f"| {row['pair_swaps']['front']} / {row['pair_swaps']['back']} |" in table
    # The rendered clip is cached: a second run renders nothing again.
    frame = tmp_path / "cache" / "walk" / "clip" / "0000000_rgb.png"
    written = frame.stat().st_mtime_ns
    cfg = bench_fit.FitBenchConfig(clips=("walk",), frames=2, resolution=64, spp=2, fit_set=TINY_FIT, cache=str(tmp_path / "cache"))
    bench_fit.run(cfg, tmp_path / "again")
    assert frame.stat().st_mtime_ns == written


def test_part_pck_counts_the_legs_and_the_tail_apart():
    """Hand-made landmarks, box 100 px (threshold 10 px), 2 frames: one leg landmark of 24 off by 11 px,
    the tail off by 20 px in one frame and hidden in the other, a hidden leg landmark off by 50."""
    import numpy as np

    from ponymitsuba.mesh.landmarks import NAMES

    target = np.zeros((2, 20, 2))
    predicted = target.copy()
    visible = np.ones((2, 20), dtype=bool)
    boxes = np.array([[0.0, 0.0, 100.0, 50.0]] * 2)
    hoof, knee, tail = NAMES.index("front_left_hoof"), NAMES.index("back_right_knee"), NAMES.index("tail")
    predicted[0, hoof, 0] = 11.0
    predicted[1, knee, 1] = 50.0
    visible[1, knee] = False
    predicted[0, tail, 1] = 20.0
    visible[1, tail] = False
    scores = bench_fit.part_pck(predicted, target, visible, boxes)
    assert scores == {"pck_legs": 22 / 23, "pck_tail": 0.0}
    visible[0, tail] = False
    assert "pck_tail" not in bench_fit.part_pck(predicted, target, visible, boxes)


def test_the_clips_are_not_the_readme_clip_and_cover_every_gait():
    from ponymitsuba.data.gaits import GAITS

    horse = [c for c in bench_fit.CLIPS if c.source == "horse"]
    assert len(bench_fit.CLIPS) >= 8 and all(c.start > 0 for c in horse)  # the README clip: frames 0-9
    assert {c.start for c in horse} == {12, 24, 36}
    assert {c.gait for c in bench_fit.CLIPS if c.source == "builtin"} == set(GAITS) - {"gallop"}
    assert len({c.name for c in bench_fit.CLIPS}) == len(bench_fit.CLIPS)
    with pytest.raises(InputError, match="unknown clip"):
        bench_fit.run(bench_fit.FitBenchConfig(clips=("nope",)), "unused")


def test_bench_fit_resumes_finished_clips(tmp_path, monkeypatch):
    """A second run reuses a finished fit made from the same settings, refits on another fit config, and --overwrite refits."""
    import ponymitsuba.train.fit as fit_package

    calls = []
    real_fit_clip = fit_package.fit_clip

    def counting_fit_clip(*args, **kwargs):
        calls.append(args[2])
        return real_fit_clip(*args, **kwargs)

    monkeypatch.setattr(fit_package, "fit_clip", counting_fit_clip)
    cfg = bench_fit.FitBenchConfig(clips=("walk",), frames=2, resolution=64, spp=2, fit_set=TINY_FIT, cache=str(tmp_path / "cache"))
    first = bench_fit.run(cfg, tmp_path / "out")
    assert len(calls) == 1 and first["rows"][0]["reused"] is False
    assert json.loads((tmp_path / "out" / "fit_bench.json").read_text())["rows"][0]["clip"] == "walk"  # written as each clip ends
    again = bench_fit.run(cfg, tmp_path / "out")
    assert len(calls) == 1 and again["rows"][0]["reused"] is True
    assert again["rows"][0]["mask_iou"] == first["rows"][0]["mask_iou"]
    other = bench_fit.FitBenchConfig(**{**cfg.__dict__, "fit_set": TINY_FIT + ("fine_steps=2",)})
    assert bench_fit.run(other, tmp_path / "out")["rows"][0]["reused"] is False and len(calls) == 2
    (tmp_path / "out" / "fits" / "walk" / "metrics.json").unlink()  # a fit killed before its last file: not finished
    assert bench_fit.run(other, tmp_path / "out")["rows"][0]["reused"] is False and len(calls) == 3
    bench_fit.run(bench_fit.FitBenchConfig(**{**other.__dict__, "overwrite": True}), tmp_path / "out")
    assert len(calls) == 4


def test_a_fit_config_field_added_since_at_its_default_still_matches():
    from dataclasses import asdict

    from ponymitsuba.train.fit import FitConfig

    wanted = json.loads(json.dumps({"clip": {"name": "walk"}, "frames": 10, "resolution": 256, "spp": 16, "fit_config": asdict(FitConfig())}))
    older = json.loads(json.dumps(wanted))
    del older["fit_config"]["fine_score_every"]  # a marker written before the field existed
    assert bench_fit._same_fit(older, wanted)
    changed = json.loads(json.dumps(wanted))
    changed["fit_config"]["fine_score_every"] = 20
    assert not bench_fit._same_fit(older, changed)  # the new field away from its default: another fit
    # a field whose default is not what the fit did before it existed (fine_race_steps: every finalist finished)
    del older["fit_config"]["fine_race_steps"]
    assert not bench_fit._same_fit(older, wanted)
    assert bench_fit._same_fit(older, {**wanted, "fit_config": {**wanted["fit_config"], "fine_race_steps": 0}})
    uncalibrated = json.loads(json.dumps(wanted))
    del uncalibrated["fit_config"]["rgb_level"]  # fitted before the RGB weight was calibrated: at rgb_weight throughout
    assert not bench_fit._same_fit(uncalibrated, wanted)
    assert bench_fit._same_fit(uncalibrated, {**wanted, "fit_config": {**wanted["fit_config"], "rgb_level": None}})
    flexion_only = json.loads(json.dumps(wanted))
    del flexion_only["fit_config"]["strand_tail_side"]  # fitted before the strand tail's side was searched
    assert not bench_fit._same_fit(flexion_only, wanted)
    assert bench_fit._same_fit(flexion_only, {**wanted, "fit_config": {**wanted["fit_config"], "strand_tail_side": False}})
    assert not bench_fit._same_fit({**older, "frames": 5}, wanted)
    removed = json.loads(json.dumps(older))
    removed["fit_config"]["a_removed_move"] = True
    assert not bench_fit._same_fit(removed, wanted)
    assert not bench_fit._same_fit(None, wanted)


def test_seeds_fit_each_clip_with_the_seeds_after_the_configs_and_summarise_their_spread(tmp_path, monkeypatch):
    """--seeds 2: each clip is fitted with the fit config's seed and the next one, the first in
    fits/<clip>/ as before (an earlier one-seed fit is reused), the second in fits/<clip>@seed<S>/;
    the rows carry their seed and the summary the mean over clips of the largest minus the smallest
    seed's figure."""
    import ponymitsuba.train.fit as fit_package

    seeds = []
    real_fit_clip = fit_package.fit_clip

    def recording_fit_clip(data, mesh, out, cfg, **kwargs):
        seeds.append((out.name, cfg.seed))
        return real_fit_clip(data, mesh, out, cfg, **kwargs)

    monkeypatch.setattr(fit_package, "fit_clip", recording_fit_clip)
    cfg = bench_fit.FitBenchConfig(clips=("walk",), frames=2, resolution=64, spp=2, fit_set=TINY_FIT + ("seed=5",), cache=str(tmp_path / "cache"))
    bench_fit.run(cfg, tmp_path / "out")
    report = bench_fit.run(bench_fit.FitBenchConfig(**{**cfg.__dict__, "seeds": 2}), tmp_path / "out")
    assert seeds == [("walk", 5), ("walk@seed6", 6)]  # the one-seed fit reused as the first seed
    assert [(row["fit_seed"], row["reused"]) for row in report["rows"]] == [(5, True), (6, False)]
    ious = [row["mask_iou"] for row in report["rows"]]
    assert report["summary"]["mask_iou"]["spread"] == pytest.approx(abs(ious[0] - ious[1]))
    assert report["summary"]["mask_iou"]["mean"] == pytest.approx(sum(ious) / 2)
    table = (tmp_path / "out" / "fit_bench.md").read_text()
    assert "| walk (seed 6) |" in table and "**spread**" in table
    with pytest.raises(InputError, match="seeds must be >= 1"):
        bench_fit.run(bench_fit.FitBenchConfig(**{**cfg.__dict__, "seeds": 0}), tmp_path / "out")


def test_summarise_hand_computed():
    rows = [{"clip": "a", "mask_iou": 0.8}, {"clip": "a", "mask_iou": 0.6}, {"clip": "b", "mask_iou": 0.9}]
    summary = bench_fit.summarise(rows)["mask_iou"]
    assert summary == pytest.approx({"min": 0.6, "mean": 2.3 / 3, "spread": 0.2})  # b has one seed: no spread of its own
    assert "spread" not in bench_fit.summarise(rows[1:])["mask_iou"]


def test_markdown_table_hand_made_rows():
    """Two hand-made rows: scores to 3 decimals, seconds whole in the rows and the summary, the RGB
    weight ("-" where the fit did not calibrate it), the camera's elevation last (fit / clip; "-" where
    the fit did not log it)."""
    figures = {"mask_iou": 0.9, "pck_all": 0.8, "pck_visible": 0.75, "leg_swap_rate": 0.1, "pck_legs": 0.7, "pck_tail": 1.0}
    rows = [{"clip": "walk", **figures, "seconds": 171.936, "phase_seconds": {"coarse": 20.4}, "pair_swaps": {"front": "01", "back": "00"}, "rgb_weight": 8.0731,
             "elevation": 10.0, "fit_elevation": 7.349},
            {"clip": "trot", **figures, "seconds": 200.2, "phase_seconds": {"coarse": 30.6}, "pair_swaps": {"front": "00", "back": "10"}}]
    table = bench_fit.markdown_table({"rows": rows, "summary": bench_fit.summarise(rows)}).splitlines()
    assert table[2] == "| walk | 0.900 | 0.800 | 0.750 | 0.100 | 0.700 | 1.000 | 172 | coarse 20 | 01 / 00 | 8.073 | 7.3 / 10 |"
    assert table[3].endswith("| 200 | coarse 31 | 00 / 10 | - | - |")
    assert table[4] == "| **min** | 0.900 | 0.800 | 0.750 | 0.100 | 0.700 | 1.000 | 172 | | | | |"
    assert table[5].startswith("| **mean** |") and "| 186 |" in table[5]
    assert all(line.count("|") == table[0].count("|") for line in table)
