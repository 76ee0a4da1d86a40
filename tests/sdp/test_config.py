from __future__ import annotations

import pytest

from sdp.config import ModelConfig, TaskSpec, TrainConfig


def test_defaults_are_valid_and_round_trip() -> None:
    cfg = ModelConfig()
    assert (cfg.n_obs_steps, cfg.horizon, cfg.n_action_steps) == (2, 10, 8)
    assert (cfg.n_experts, cfg.top_k, cfg.num_train_timesteps, cfg.num_inference_steps) == (8, 2, 100, 10)
    assert ModelConfig.from_dict({**cfg.to_dict(), "from_the_future": 1}) == cfg
    assert TrainConfig.from_dict(TrainConfig().to_dict()) == TrainConfig()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_emb": 100, "n_head": 3}, "divisible"),
        ({"n_action_steps": 12}, "fit in horizon"),
        ({"top_k": 9}, "top_k"),
        ({"p_drop": 1.5}, "p_drop"),
        ({"num_inference_steps": 0}, "num_inference_steps"),
        ({"n_layer": 0}, "n_layer"),
    ],
)
def test_model_config_rejects_bad_values(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ModelConfig(**kwargs)


def test_task_spec_validation_and_aliases() -> None:
    spec = TaskSpec("lift", {"object-state": 10, "robot0_eef_pos": 3})
    assert spec.obs_keys == ["object", "robot0_eef_pos"] and spec.obs_dim == 13
    with pytest.raises(ValueError, match="task name"):
        TaskSpec("bad name!", {"x": 1})
    with pytest.raises(ValueError, match="given twice"):
        TaskSpec("t", {"object": 1, "object-state": 1})
    with pytest.raises(ValueError, match="at least one"):
        TaskSpec("t", {})
    with pytest.raises(ValueError, match="ffn_adapter must be >= 0"):
        TaskSpec("t", {"x": 1}, ffn_adapter=-1)
    adapted = TaskSpec("t", {"x": 1}, ffn_adapter=32)
    assert TaskSpec.from_dict(adapted.to_dict()) == adapted
    old = {k: v for k, v in adapted.to_dict().items() if k != "ffn_adapter"}  # written before the field
    assert TaskSpec.from_dict(old).ffn_adapter == 0


def test_train_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="lr"):
        TrainConfig(lr=0)
    with pytest.raises(ValueError, match="device"):
        TrainConfig(device="tpu")
