"""The main job end to end at toy sizes: every phase runs, a second run skips them, a killed phase loses nothing."""

from __future__ import annotations

import json

import pytest

from ponymitsuba.errors import InputError
from ponymitsuba.train import demo as D

# Seconds, not minutes: 4 clips of 6 frames at 48 px, 2 steps a stage, a 2-frame fit with short searches.
TINY = D.DemoPreset(
    clips=4, heldout=1, frames=6, resolution=48, stage1_steps=2, stage2_steps=2, fit_frames=2, fit_resolution=32,
    motions=1, chain_frames=9, video_resolution=48, spp=2, eval_samples=4, animal_resolution=64,
    fit_set=("hypotheses=2", "hypothesis_steps=2", "candidates=1", "candidate_steps=2", "coarse_steps=2", "coarse_candidates=1",
             "fine_steps=2", "library_motions=1", "restarts=1", "pose_library=false", "leg_swaps=false", "bone_search=false",
             "tail_root_search=false", "propagate_reach=0", "refine_rig=false", "finish_finalists=false", "fit_faces=800"),
    # The network teacher: the refined one's cache costs 8 s a clip (tests/test_stage2.py covers it).
    stage1_set=("refine.steps=5",),
    stage2_set=("teacher=network",),
)

ALL = D.PHASES


@pytest.fixture(scope="module")
def tiny_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    lines = []
    summary = D.run_main_demo(out, TINY, show_progress=False, log=lines.append)
    return out, summary, lines


def test_every_phase_runs_and_records_its_outputs(tiny_demo):
    out, summary, _ = tiny_demo
    assert list(summary["phases"]) == list(ALL)
    for phase in ALL:
        assert (out / ".demo" / f"{phase}.json").is_file()
    assert (out / "animal" / "frame.png").is_file()
    assert (out / "runs" / "stage1" / "summary.json").is_file()
    assert (out / "runs" / "stage2" / "evaluation.json").is_file()
    assert (out / "fit" / "poses.json").is_file() and not (out / "fit.partial").exists()
    short = json.loads((out / "motions" / "short" / "motions.json").read_text())
    chained = json.loads((out / "motions" / "chained" / "motions.json").read_text())
    assert len(short["motions"]) == 1 and len(short["motions"][0]["frames"]) == TINY.frames
    assert len(chained["motions"][0]["frames"]) == TINY.chain_frames
    report = summary["phases"]["evaluate"]["report"]
    assert report["generation"]["generated"]["motions"] == TINY.eval_samples
    for name in ("short", "chained", "fit"):
        assert (out / "export" / f"{name}.glb").stat().st_size > 1000
    page = (out / "report.html").read_text()
    for part in ("Metrics", "MCD", "<svg", "strip_short_motion_000.png", "report_files/viewer.html", "fit.glb"):
        assert part in page, part
    assert (out / "report_files" / "strip_chained_motion_000.png").is_file()
    viewer = (out / "report_files" / "viewer.html").read_text()
    assert "data:model/gltf-binary;base64," in viewer  # inlined: opens from disk with no server


def test_a_second_run_skips_what_is_done(tiny_demo):
    out, _, _ = tiny_demo
    lines = []
    again = D.run_main_demo(out, TINY, show_progress=False, log=lines.append)
    assert all("skipped" in line for line in lines), lines
    assert again["seconds_this_run"] < 5.0


def test_a_killed_phase_leaves_no_marker_and_is_redone(tiny_demo, monkeypatch):
    out, _, _ = tiny_demo
    marker = out / ".demo" / "generate.json"
    marker.unlink()

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setitem(D._RUNNERS, "generate", killed)
    with pytest.raises(KeyboardInterrupt):
        D.run_main_demo(out, TINY, show_progress=False, log=lambda _: None)
    assert not marker.exists()
    monkeypatch.undo()
    lines = []
    D.run_main_demo(out, TINY, show_progress=False, log=lines.append)
    assert marker.is_file()
    redone = [line for line in lines if "skipped" not in line]
    assert len(redone) == 6, lines  # generate, and export and report that read it: "... " and ": N s" each


def test_another_preset_in_the_same_folder_is_refused(tiny_demo):
    out, _, _ = tiny_demo
    other = D.DemoPreset(**{**TINY.__dict__, "stage1_steps": 3})
    with pytest.raises(InputError, match="stage1_steps"):
        D.run_main_demo(out, other, only=("animal",), show_progress=False, log=lambda _: None)


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(InputError, match="unknown demo preset"):
        D.run_main_demo(tmp_path, "huge", log=lambda _: None)
    with pytest.raises(InputError, match="unknown demo phase"):
        D.run_main_demo(tmp_path, TINY, only=("stage3",), log=lambda _: None)
    with pytest.raises(InputError, match="heldout"):
        D.run_main_demo(tmp_path, D.DemoPreset(clips=2, heldout=2), log=lambda _: None)


def test_loss_curve_svg_scales_and_skips_bad_values():
    from ponymitsuba.report import loss_curve_svg

    assert loss_curve_svg([0], [1.0], "one point") == ""
    assert loss_curve_svg([0, 1, 2], [float("nan"), 1.0, float("inf")], "one finite") == ""
    linear = loss_curve_svg([0, 1, 2], [3.0, 2.0, 1.0], "linear")
    assert "(log)" not in linear and ">3<" in linear and ">1<" in linear  # axis labels: the max and the min
    log = loss_curve_svg([0, 10, 20], [100.0, 10.0, 1.0], "log")
    assert "(log)" in log and ">100<" in log
    # the curve's first point is top-left, the last bottom-right of the plot box (48..410 x 22..174)
    first, *_, last = log.split('points="')[1].split('"')[0].split()
    assert first == "48.0,22.0" and last == "410.0,174.0"
