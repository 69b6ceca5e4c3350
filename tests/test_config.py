import json

import pytest

from vlaad_plugin import ScorerConfig
from vlaad_plugin.config import IMAGENET_MEAN


@pytest.mark.parametrize("preset", ["tiny", "embedded", "base"])
def test_presets_round_trip_through_json(preset):
    cfg = getattr(ScorerConfig, preset)()
    again = ScorerConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg
    assert cfg.num_frames == 8


def test_sizes():
    assert ScorerConfig.base().image_size == 224 and ScorerConfig.base().video_dim == 512
    assert ScorerConfig.embedded().text_dim == 384 and ScorerConfig.embedded().image_size == 128
    tiny = ScorerConfig.tiny(use_adapter=False)
    assert tiny.embed_dim == tiny.video_dim


def test_config_is_frozen_and_owns_its_dict():
    xclip = ScorerConfig.tiny().to_dict()["xclip"]
    cfg = ScorerConfig(xclip=xclip)
    xclip["vision_config"]["num_frames"] = 4
    assert cfg.num_frames == 8
    with pytest.raises(AttributeError):
        cfg.adapter_hidden = 3


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"adapter_hidden": 0}, "ScorerConfig.adapter_hidden: expected an int >= 1, got 0"),
        (
            {"text_encoder": "bert"},
            "ScorerConfig.text_encoder: expected one of ('xclip', 'minilm'), got 'bert'",
        ),
        ({"mil_gamma": 0.0}, "ScorerConfig.mil_gamma: expected a number > 0.0, got 0.0"),
        (
            {"image_std": (0.2, 0.0, 0.2)},
            "ScorerConfig.image_std: expected > 0 per channel, got (0.2, 0.0, 0.2)",
        ),
        (
            {"image_mean": (0.5, 0.5)},
            "ScorerConfig.image_mean: expected 3 finite floats, got (0.5, 0.5)",
        ),
        ({"snippet_stride": 0}, "ScorerConfig.snippet_stride: expected an int >= 1, got 0"),
    ],
)
def test_invalid_values_are_named(kwargs, message):
    with pytest.raises(ValueError) as err:
        ScorerConfig.tiny(**kwargs)
    assert str(err.value) == message


def test_unknown_keys_are_an_error():
    data = ScorerConfig.tiny().to_dict()
    data["adaptor_hidden"] = 128
    with pytest.raises(ValueError, match=r"ScorerConfig: unknown keys \['adaptor_hidden'\]"):
        ScorerConfig.from_dict(data)


def test_from_xclip_dir_reads_the_checkpoints_own_normalisation(tmp_path):
    raw = {"model_type": "xclip", **ScorerConfig.tiny().xclip, "architectures": ["XCLIPModel"]}
    (tmp_path / "config.json").write_text(json.dumps(raw))
    (tmp_path / "preprocessor_config.json").write_text(
        json.dumps({"image_mean": list(IMAGENET_MEAN), "image_std": [0.229, 0.224, 0.225]})
    )
    cfg = ScorerConfig.from_xclip_dir(tmp_path)
    assert cfg.image_mean == IMAGENET_MEAN and cfg.image_std == (0.229, 0.224, 0.225)
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "clip"}))
    with pytest.raises(ValueError, match="expected model_type 'xclip', got 'clip'"):
        ScorerConfig.from_xclip_dir(tmp_path)


def test_an_int_mil_gamma_keeps_its_type_in_the_stored_config():
    # config.json is stored as given: validation must not turn 10 into 10.0.
    assert ScorerConfig.tiny(mil_gamma=10).to_dict()["mil_gamma"] == 10
    assert isinstance(ScorerConfig.tiny(mil_gamma=10).to_dict()["mil_gamma"], int)
