"""ponymitsuba.config: typed configs <-> JSON, strict reading, dotted overrides, presets, field docs."""

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from ponymitsuba.cli import main
from ponymitsuba.config import apply_overrides, diff_configs, field_docs, from_dict, load_config, save_config, to_dict
from ponymitsuba.errors import InputError
from ponymitsuba.train.task import ExperimentConfig, preset, preset_names
from ponymitsuba.train.toy import ToyConfig


@dataclass
class EncoderConfig:
    """An encoder, to exercise every supported field type."""

    dim: int = 4
    """Feature size."""

    backend: Literal["resnet", "dino_vit"] = "resnet"
    """Which network."""

    weights: Path | None = None
    """Pretrained weights."""

    scales: tuple[float, ...] = (1.0, 0.5)
    """Input scales."""

    crop: tuple[int, int] = (64, 64)
    """Crop size (two values)."""

    freeze: bool = False
    """Keep the weights fixed."""

    layers: list[str] = field(default_factory=lambda: ["a", "b"])
    """Layer names."""

    lr_scale: dict[str, float] = field(default_factory=dict)
    """Per-layer learning-rate factors."""


@dataclass
class ModelConfig:
    """A model holding an encoder."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    """The encoder."""

    head: EncoderConfig | None = None
    """An optional second encoder."""


def test_preset_round_trips_through_json_and_files(tmp_path):
    cfg = preset("toy")
    cfg.model.hidden = (5, 7)
    data = json.loads(json.dumps(to_dict(cfg)))
    assert data["model"]["hidden"] == [5, 7]
    back = from_dict(ExperimentConfig, data)
    assert type(back) is ToyConfig and back == cfg and back.model.hidden == (5, 7)
    save_config(tmp_path / "run" / "config.json", cfg)
    assert load_config(tmp_path / "run" / "config.json") == cfg
    assert load_config(tmp_path / "run") == cfg  # a run folder names its config.json
    assert not list((tmp_path / "run").glob(".*"))  # no temporary left beside it


def test_every_preset_round_trips():
    names = preset_names()
    assert "toy" in names
    for name in names:  # every stage's config uses only field types config.py can read back
        cfg = preset(name)
        assert from_dict(ExperimentConfig, json.loads(json.dumps(to_dict(cfg)))) == cfg, name


def test_nested_types_are_read_and_converted():
    data = {"encoder": {"dim": 8, "backend": "dino_vit", "weights": "w.pt", "scales": [1, 2.5], "crop": [32, 48],
                        "freeze": True, "layers": ["x"], "lr_scale": {"x": 2}},
            "head": {"dim": 2}}
    cfg = from_dict(ModelConfig, data)
    assert cfg.encoder == EncoderConfig(8, "dino_vit", Path("w.pt"), (1.0, 2.5), (32, 48), True, ["x"], {"x": 2.0})
    assert isinstance(cfg.encoder.scales[0], float) and isinstance(cfg.encoder.lr_scale["x"], float)
    assert cfg.head == EncoderConfig(dim=2)
    assert from_dict(ModelConfig, {}) == ModelConfig()  # missing keys take their defaults
    assert from_dict(ModelConfig, to_dict(cfg)) == cfg


@pytest.mark.parametrize("data, words", [
    ({"encoder": {"dimm": 3}}, ["encoder.dimm", "unknown key", "did you mean 'dim'"]),
    ({"encoder": {"dim": "8"}}, ["encoder.dim", "expected an integer", '"8" (str)']),
    ({"encoder": {"dim": True}}, ["encoder.dim", "expected an integer"]),
    ({"encoder": {"dim": 2.5}}, ["encoder.dim", "expected an integer"]),
    ({"encoder": {"backend": "vgg"}}, ["encoder.backend", '"resnet", "dino_vit"', '"vgg"']),
    ({"encoder": {"scales": [1, "x"]}}, ["encoder.scales[1]", "expected a number"]),
    ({"encoder": {"crop": [1, 2, 3]}}, ["encoder.crop", "expected 2 values"]),
    ({"encoder": {"freeze": 1}}, ["encoder.freeze", "expected true or false"]),
    ({"encoder": 3}, ["encoder", "expected a mapping"]),
    ({"head": {"dim": None}}, ["head.dim", "expected an integer"]),
    ({"encoder": {"lr_scale": {"x": "fast"}}}, ["encoder.lr_scale.x", "expected a number"]),
])
def test_bad_values_name_the_key_path_and_the_file(data, words):
    with pytest.raises(InputError) as err:
        from_dict(ModelConfig, data, source="exp/config.json")
    message = str(err.value)
    assert message.startswith("exp/config.json: ")
    for word in words:
        assert word in message


def test_stage_picks_the_config_class_and_bad_files_are_named(tmp_path):
    assert type(from_dict(ExperimentConfig, {"stage": "toy"})) is ToyConfig
    with pytest.raises(InputError, match=r"stage: unknown stage 'nope'; stages: .*toy"):
        from_dict(ExperimentConfig, {"stage": "nope"})
    with pytest.raises(InputError, match=r"stage: missing"):
        from_dict(ExperimentConfig, {"trainer": {}})
    bad = tmp_path / "config.json"
    bad.write_text(json.dumps({"stage": "toy", "model": {"encoder": {"dim": 3}}}))
    with pytest.raises(InputError) as err:
        load_config(bad)
    assert str(err.value).startswith(f"{bad}: model.encoder: unknown key")
    bad.write_text("{not json")
    with pytest.raises(InputError, match=f"^{bad}: cannot read the config"):
        load_config(bad)
    with pytest.raises(InputError, match="no such config file"):
        load_config(tmp_path / "missing.json")
    with pytest.raises(InputError, match="unknown preset 'nope'"):
        load_config("nope")


def test_dotted_overrides():
    cfg = apply_overrides(preset("toy"), ["trainer.steps=2", "model.activation=relu", "model.hidden=[4, 4]",
                                          "trainer.grad_clip=1", "data.input_noise=0"])
    assert cfg.trainer.steps == 2 and cfg.model.activation == "relu" and cfg.model.hidden == (4, 4)
    assert cfg.trainer.grad_clip == 1.0 and isinstance(cfg.trainer.grad_clip, float)
    assert apply_overrides(cfg, ["trainer.grad_clip=null"]).trainer.grad_clip is None
    # A JSON literal that does not fit a string field falls back to the raw text.
    model = apply_overrides(ModelConfig(), ["encoder.layers=[\"1\"]", "encoder.backend=dino_vit", "head={\"dim\": 3}"])
    assert model.encoder.layers == ["1"] and model.encoder.backend == "dino_vit" and model.head.dim == 3
    assert apply_overrides(ModelConfig(), ["encoder.lr_scale.conv1=0.5"]).encoder.lr_scale == {"conv1": 0.5}
    assert preset("toy").trainer.steps != 2  # the preset itself is untouched


@pytest.mark.parametrize("override, words", [
    ("trainer.stepz=3", ["--set trainer.stepz=3", "trainer.stepz", "did you mean 'steps'"]),
    ("trainer.steps=abc", ["trainer.steps", "expected an integer", '"abc" (str)']),
    ("trainer.steps=1.5", ["trainer.steps", "expected an integer", "1.5 (float)"]),  # the JSON value's error, not the string retry's
    ("trainer.steps.x=1", ["trainer.steps is not a group"]),
    ("nothing.here=1", ["nothing: unknown key"]),
    ("trainer.steps", ["expected KEY=VALUE"]),
    ("model.activation=gelu", ["model.activation", '"tanh", "relu"']),
])
def test_bad_overrides_name_the_key(override, words):
    with pytest.raises(InputError) as err:
        apply_overrides(preset("toy"), [override])
    for word in words:
        assert word in str(err.value)


def test_diff_lists_changed_leaves():
    a, b = to_dict(preset("toy")), to_dict(apply_overrides(preset("toy"), ["trainer.steps=7", "model.hidden=[3]"]))
    assert [key for key, _, _ in diff_configs(a, b)] == ["model.hidden", "trainer.steps"]
    assert diff_configs(a, a) == []


def test_every_config_field_has_a_docstring():
    classes = {type(preset(name)) for name in preset_names()}
    assert ToyConfig in classes
    missing = [f"{cls.__name__}.{key}" for cls in sorted(classes, key=lambda c: c.__name__) for key, doc in field_docs(cls).items() if not doc]
    assert missing == []
    docs = field_docs(ToyConfig)
    assert docs["trainer.steps"].startswith("Optimiser steps") and docs["model.dropout"].startswith("Dropout")
    assert field_docs(ModelConfig)["head.dim"] == "Feature size."


def test_cli_print_config_round_trips(tmp_path, capsys):
    assert main(["train", "--config", "toy", "--set", "trainer.steps=3", "--set", "model.hidden=[9]", "--print-config"]) == 0
    printed = capsys.readouterr().out
    expected = apply_overrides(preset("toy"), ["trainer.steps=3", "model.hidden=[9]"])
    assert json.loads(printed) == to_dict(expected)
    saved = tmp_path / "mine.json"
    saved.write_text(printed)
    assert main(["train", "--config", str(saved), "--print-config"]) == 0
    assert capsys.readouterr().out == printed
    assert main(["train", "--config", str(saved), "--set", "trainer.stepz=1", "--print-config"]) == 2
    assert "trainer.stepz: unknown key" in capsys.readouterr().err
