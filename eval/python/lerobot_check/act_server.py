"""Serves a saved LeRobot policy over openpi's websocket protocol (the `websockets` package and
msgpack with numpy arrays as openpi encodes them), reading the observation dict `h2r eval --policy
ws://…` sends and calling the policy exactly as lerobot-eval does (preprocess_observation, the
saved pre/postprocessors, select_action). Prints `listening on PORT`."""

import argparse

import msgpack
import numpy as np
import torch
import websockets.sync.server
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.utils import preprocess_observation
from lerobot.policies.factory import make_policy, make_pre_post_processors

from h2r.lerobot import H2REnvConfig

parser = argparse.ArgumentParser()
parser.add_argument("--policy", required=True)
parser.add_argument("--port", type=int, default=0)
args = parser.parse_args()


def unpack_array(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    return obj


def pack_array(obj):
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    return obj


cfg = PreTrainedConfig.from_pretrained(args.policy)
cfg.pretrained_path = args.policy
cfg.device = "cpu"
policy = make_policy(cfg=cfg, env_cfg=H2REnvConfig())
policy.eval()
pre, post = make_pre_post_processors(
    policy_cfg=cfg, pretrained_path=args.policy, preprocessor_overrides={"device_processor": {"device": "cpu"}}
)
metadata = {"h2r/inputs": ["robot_rgb", "proprio", "instruction"], "h2r/execute": 1, "h2r/policy": "lerobot-act"}


def handler(conn):
    conn.send(msgpack.packb(metadata, default=pack_array))
    for message in conn:
        obs = msgpack.unpackb(message, object_hook=unpack_array)
        if obs.get("h2r/episode_start"):
            policy.reset()
        state = np.concatenate(
            [obs["observation/state"], obs["observation/joint_position"], obs["observation/joint_velocity"]]
        )
        env_obs = {"pixels": obs["observation/image"][None].copy(), "agent_pos": state[None]}
        o = preprocess_observation(env_obs)
        o["task"] = [obs.get("prompt", "")]
        with torch.no_grad():
            action = post(policy.select_action(pre(o)))
        a = action.to("cpu").numpy().astype(np.float64)
        conn.send(msgpack.packb({"actions": a}, default=pack_array))


with websockets.sync.server.serve(handler, "127.0.0.1", args.port, compression=None, max_size=None) as server:
    print(f"listening on {server.socket.getsockname()[1]}", flush=True)
    server.serve_forever()
