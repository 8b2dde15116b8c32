"""Model config: defaults from the paper, OmegaConf structured-config compatibility, range validation."""

from dataclasses import asdict

import pytest
from omegaconf import OmegaConf

from egg_agent.errors import ConfigError
from egg_agent.policy.config import ModelConfig, model_config_from_dict, validate


def test_defaults_are_the_paper_settings():
    cfg = ModelConfig()
    assert (cfg.mtrnn.cf_size, cfg.mtrnn.cs_size, cfg.mtrnn.tau_cf, cfg.mtrnn.tau_cs) == (30, 7, 5.0, 32.0)
    assert (cfg.feedback.motor, cfg.feedback.image) == (0.8, 0.6)
    assert (cfg.cae.mid_whole, cfg.cae.mid_trimmed, cfg.cae.channels) == (20, 30, [8, 16, 32])
    validate(cfg)


def test_structured_config_round_trip():
    node = OmegaConf.structured(ModelConfig)
    node.feedback.motor = 0.5
    validate(node)
    cfg = model_config_from_dict(node)
    assert cfg.feedback.motor == 0.5 and cfg == model_config_from_dict(asdict(cfg))


@pytest.mark.parametrize(
    "patch,msg",
    [
        ({"feedback": {"motor": 1.5}}, "model.feedback.motor: expected a value in [0, 1], got 1.5"),
        ({"mtrnn": {"tau_cs": 0.5}}, "model.mtrnn.tau_cs: expected a time constant >= 1, got 0.5"),
        ({"mtrnn": {"cf_size": 0}}, "model.mtrnn.cf_size: expected a positive integer, got 0"),
        ({"cae": {"image_size": 100}}, "model.cae.image_size: expected a multiple of 8"),
        ({"modalities": ["motor", "sonar"]}, "model.modalities: expected names from"),
        ({"cae": {"mid_trimmed": -1}}, "model.cae.mid_trimmed"),
        ({"mtrnn": {"depth": 3}}, "model.mtrnn.depth: expected one of the keys"),
        ({"fixed_attention": 0.5}, "model.fixed_attention: expected 1.0 with attention on"),
        ({"attention": False, "fixed_attention": 0.0}, "model.fixed_attention: expected a number in (0, 1]"),
        ({"attention": False, "fixed_attention": 1.5}, "model.fixed_attention: expected a number in (0, 1]"),
    ],
)
def test_validation_errors_name_the_key(patch, msg):
    data = asdict(ModelConfig())
    for k, v in patch.items():
        if isinstance(v, dict):
            data[k].update(v)
        else:
            data[k] = v
    with pytest.raises(ConfigError) as e:
        model_config_from_dict(data)
    assert str(e.value).startswith(msg) and "\n" not in str(e.value)
