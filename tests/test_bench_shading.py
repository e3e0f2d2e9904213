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
