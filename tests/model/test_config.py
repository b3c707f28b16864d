"""Named configs and their serialisation."""

import pytest

from lidarup_jax.model.config import CONFIG_NAMES, Config, ModelConfig, TrainConfig, config_from_dict, config_to_dict, load_config


def test_all_paper_configs_load_with_their_masks():
    expected = {
        "a": (("upsample",), (2, 4, 8)),
        "b": (("upsample",), (2,)),
        "c": (("upsample",), (4,)),
        "d": (("upsample",), (8,)),
        "e": (("simple", "jitter", "pepper", "upsample"), (4,)),
        "f": (("simple", "jitter", "pepper", "upsample"), (2, 4, 8)),
        "g": (("simple", "pepper", "upsample"), (4,)),
        "h": (("simple", "jitter", "upsample"), (4,)),
        "i": (("jitter", "upsample"), (4,)),
        "j": (("upsample",), (4,)),
    }
    for name, (families, factors) in expected.items():
        cfg = load_config(name)
        assert cfg.masks.families == families and cfg.masks.upsample_factors == factors
        assert cfg.model == ModelConfig() and (cfg.image.height, cfg.image.width) == (64, 1024)
        assert cfg.eval_ratio == 4 and cfg.sample_steps == 8
    assert load_config("C") == load_config("c")
    assert load_config("r2dm").masks.unconditional
    assert set(expected) | {"tiny", "r2dm"} == set(CONFIG_NAMES)


def test_r2dm_training_defaults():
    t = load_config("c").train
    assert (t.learning_rate, t.adam_b1, t.adam_b2, t.weight_decay, t.adam_eps) == (1e-4, 0.9, 0.99, 0.0, 1e-8)
    assert (t.warmup_steps, t.total_steps, t.batch_size, t.grad_clip_norm) == (10_000, 300_000, 8, 1.0)
    assert (t.ema_decay, t.ema_every, t.ema_start) == (0.995, 10, 10_000)


def test_unknown_config_name_lists_known_ones():
    with pytest.raises(ValueError, match="unknown config 'z'.*tiny"):
        load_config("z")


def test_configs_are_hashable_and_round_trip():
    for name in CONFIG_NAMES:
        cfg = load_config(name)
        hash(cfg)
        assert config_from_dict(config_to_dict(cfg)) == cfg


def test_bad_fields_are_rejected():
    d = config_to_dict(load_config("c"))
    d["model"]["bogus"] = 1
    with pytest.raises(ValueError, match="bogus"):
        config_from_dict(d)
    with pytest.raises(ValueError, match="divisible"):
        Config(train=TrainConfig(crop_width=100))
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=0)


def test_json_config_files(tmp_path):
    import json

    cfg = load_config("tiny")
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(config_to_dict(cfg)))
    assert load_config(str(path)) == cfg
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        load_config(str(tmp_path / "bad.json"))
    with pytest.raises(ValueError, match="missing.json"):
        load_config(str(tmp_path / "missing.json"))


def test_per_level_residual_blocks():
    m = ModelConfig(num_res_blocks=(1, 2, 1, 2))
    assert m.blocks_per_level == (1, 2, 1, 2) and ModelConfig().blocks_per_level == (3, 3, 3, 3)
    assert ModelConfig(num_res_blocks=[1, 2, 1, 2]) == m  # a list (e.g. from JSON) becomes a tuple
    hash(ModelConfig(num_res_blocks=[1, 2, 1, 2]))
    cfg = Config(model=m)
    assert config_from_dict(config_to_dict(cfg)) == cfg
    with pytest.raises(ValueError, match=r"num_res_blocks \(1, 2\) needs one entry per level \(4 levels\)"):
        ModelConfig(num_res_blocks=(1, 2))
    for bad in (0, (1, 0, 1, 1), 1.5, True):
        with pytest.raises(ValueError, match="num_res_blocks"):
            ModelConfig(num_res_blocks=bad)


def test_architecture_divisibility_is_checked():
    with pytest.raises(ValueError, match="num_heads 3 must divide the attention widths 512 and 256"):
        ModelConfig(num_heads=3)
    with pytest.raises(ValueError, match=r"channels \[12, 12, 24, 48, 96\] must be divisible by num_groups 8"):
        ModelConfig(base_channels=12)
    with pytest.raises(ValueError, match="temb_channels"):
        ModelConfig(temb_channels=0)
    assert ModelConfig(base_channels=8, channel_multipliers=(1, 3, 5, 7), num_heads=1, num_groups=1).num_levels == 4
