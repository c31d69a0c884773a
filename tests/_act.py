"""A small untrained LeRobot ACT for the tests: offline (no pretrained backbone), seeded, in eval mode.

Import it only after ``pytest.importorskip("lerobot")``.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy


def tiny_act(inputs: dict[str, int], action_dim: int, **overrides: Any) -> ACTPolicy:
    """An ACT on the vector features ``inputs`` (name -> width; ``observation.environment_state`` is ENV, the rest
    STATE) predicting ``action_dim``-D actions; ``overrides`` replace config fields (chunk_size 10,
    n_action_steps 5)."""
    features = {
        name: PolicyFeature(
            type=FeatureType.ENV if name == "observation.environment_state" else FeatureType.STATE, shape=(width,)
        )
        for name, width in inputs.items()
    }
    config = ACTConfig(
        input_features=features,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
        normalization_mapping={key: NormalizationMode.MEAN_STD for key in ("STATE", "ENV", "ACTION")},
        **{"chunk_size": 10, "n_action_steps": 5, **overrides},
        dim_model=32,
        dim_feedforward=64,
        n_heads=2,
        n_encoder_layers=1,
        n_decoder_layers=1,
        use_vae=False,
        pretrained_backbone_weights=None,
        device="cpu",
    )
    torch.manual_seed(0)
    return ACTPolicy(config).eval()
