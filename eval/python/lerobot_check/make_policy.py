"""Saves a tiny, untrained LeRobot ACT policy for the h2r env into DIR (no downloads): the
features of `--env.type=h2r`, no pretrained backbone, explicit normalisation stats. Its actions
are the stats' mean (the arm's home TCP, gripper half closed) plus a tiny learned offset, so every
action is valid and both runs execute the same ones."""

import sys

import numpy as np
import torch
from lerobot.envs.utils import env_to_policy_features
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

import h2r
from h2r.lerobot import H2REnvConfig

out = sys.argv[1]
torch.manual_seed(0)
features = env_to_policy_features(H2REnvConfig())
inputs = {k: f for k, f in features.items() if k != ACTION}
cfg = ACTConfig(
    input_features=inputs,
    output_features={ACTION: features[ACTION]},
    device="cpu",
    chunk_size=10,
    n_action_steps=10,
    pretrained_backbone_weights=None,
    dim_model=64,
    n_heads=2,
    dim_feedforward=128,
    n_encoder_layers=1,
    n_decoder_layers=1,
    use_vae=False,
)
policy = ACTPolicy(cfg)
home = h2r.H2REnv("push_box").reset(seed=1000)[0]["agent_pos"][:8].copy()
home[7] = 0.5
stats = {
    OBS_STATE: {"mean": torch.zeros(22), "std": torch.ones(22)},
    OBS_IMAGE: {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)},
    ACTION: {"mean": torch.tensor(home, dtype=torch.float32), "std": torch.full((8,), 1e-5)},
}
pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
policy.save_pretrained(out)
pre.save_pretrained(out)
post.save_pretrained(out)
print(f"saved a tiny ACT ({sum(p.numel() for p in policy.parameters()) / 1e6:.1f} M parameters) to {out}")
