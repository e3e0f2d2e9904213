"""`ponymitsuba bench shading`: a tiny run through the command line writes its table, JSON and plots."""

import json

import pytest

from ponymitsuba import cli
from ponymitsuba.bench.shading import ShadingBenchConfig
from ponymitsuba.errors import InputError


def test_bench_shading_smoke(tmp_path, capsys):
    out = tmp_path / "bench"
    code = cli.main(["bench", "shading", "--json", "--out", str(out), "--models", "shading", "--kinds", "l1", "--spaces", "srgb",
                     "--frames", "1", "--resolution", "64", "--steps", "2", "--starts", "1", "--seeds", "2", "--spp", "4",
                     "--target-spp", "4", "--ref-spp", "4"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert [(r["model"], r["kind"], r["space"]) for r in report["rows"]] == [("shading", "l1", "srgb")]
    for row in report["rows"]:
        assert len(row["trace"]) == 3 and row["trace"][0] == 1.0
        assert row["vertex_start"] > 0 and row["grad_noise"] >= 0 and row["grad_bias"] >= 0 and -1 <= row["grad_cosine"] <= 1
        assert {"root_deg", "bones_deg", "albedo", "light_deg", "steps_to_converge", "seconds_per_step"} <= row.keys()
    assert {p.name for p in out.iterdir()} == {"shading_bench.json", "shading_bench.md", "convergence.png", "final_errors.png", "noise_bias.png"}
    assert "| shading | l1 | srgb |" in (out / "shading_bench.md").read_text()


def test_bench_shading_rejects_unknown_names():
    with pytest.raises(InputError, match="unknown \\['phong'\\]"):
        ShadingBenchConfig(models=("phong",)).validate()
    with pytest.raises(InputError, match="kinds"):
        ShadingBenchConfig(kinds=("huber",)).validate()


def test_differences_are_paired_by_start():
    from ponymitsuba.bench.shading import differences

    rows = [{"model": "shading", "kind": "l1", "space": "linear", "vertex_per_start": [0.20, 0.30, 0.25]},
            {"model": "shading", "kind": "ssim", "space": "linear", "vertex_per_start": [0.10, 0.21, 0.14]},
            {"model": "shading", "kind": "l2", "space": "linear", "vertex_per_start": [0.25, 0.28, 0.27]},
            {"model": "pbr", "kind": "ssim", "space": "linear", "vertex_per_start": [0.1, 0.1, 0.1]}]  # no L1 row under pbr: no comparison
    by_kind = {d["kind"]: d for d in differences(rows)}
    assert set(by_kind) == {"ssim", "l2"}
    # ssim - l1 per start: -0.10, -0.09, -0.11: mean -0.10, sample std 0.01, standard error 0.01 / sqrt(3)
    assert by_kind["ssim"]["difference"] == pytest.approx(-0.10)
    assert by_kind["ssim"]["standard_error"] == pytest.approx(0.01 / 3 ** 0.5)
    assert by_kind["ssim"]["beyond_noise"] is True
    # l2 - l1: +0.05, -0.02, +0.02: mean 0.0167, std 0.0351, s.e. 0.0203: within the noise
    assert by_kind["l2"]["difference"] == pytest.approx(0.05 / 3)
    assert by_kind["l2"]["beyond_noise"] is False
    one_start = [dict(r, vertex_per_start=r["vertex_per_start"][:1]) for r in rows[:2]]
    assert differences(one_start)[0]["standard_error"] is None and differences(one_start)[0]["beyond_noise"] is None


def test_envmap_model_fits_the_maps_rotation(tmp_path):
    """Under "envmap" the fitted light is the environment map's rotation: its start error is light_deg, and it has a gradient."""
    from ponymitsuba.bench.shading import ShadingBenchConfig, run, sky_with_sun_lobe

    texels = sky_with_sun_lobe()
    assert texels.shape == (16, 32, 3) and float(texels.min()) > 0
    assert float(texels.amax(dim=(0, 2)).max()) > 4.0 * float(texels.amax(dim=(0, 2)).min())  # the lobe: a direction in azimuth
    cfg = ShadingBenchConfig(models=("envmap",), kinds=("l1",), spaces=("linear",), frames=1, resolution=32, steps=1, starts=1, seeds=2,
                             spp=2, target_spp=4, ref_spp=4, light_deg=20.0)
    (row,) = run(cfg)["rows"]
    assert row["light_deg_start"] == pytest.approx(20.0, abs=1e-3)
    assert row["grad_bias"] >= 0 and row["light_deg"] != row["light_deg_start"]  # one Adam step moved the rotation
