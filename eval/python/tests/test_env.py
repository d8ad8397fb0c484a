"""The gymnasium environments against the command line: every task passes gymnasium's checker, the
same seed and index give the CLI's episode frame by frame (scripted actions replayed, and one
learned-policy episode driven from Python over openpi's protocol), the vector env steps 8
environments as 8 single ones, and bad input is a clear exception."""

import json
import os
import subprocess
import time
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import h2r

ROOT = Path(__file__).resolve().parents[3]
TARGET = Path(os.environ.get("CARGO_TARGET_DIR", Path.home() / ".cache/h2r-target"))
H2R = Path(os.environ.get("H2R_BIN", TARGET / "release/h2r"))


def cli_episode(task, seed, index, out):
    """Line `index` of `h2r eval`'s episodes.jsonl for this task and seed (scripted)."""
    subprocess.run(
        [str(H2R), "eval", "--task", task, "--seed", str(seed), "--episodes", str(index + 1), "--no-render",
         "--out", str(out)],
        check=True, capture_output=True,
    )
    return (out / "episodes.jsonl").read_text().splitlines()[index]


@pytest.mark.parametrize("task", h2r.TASKS)
def test_every_task_passes_gymnasiums_checker(task):
    env = gymnasium.make(h2r.env_id(task), render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    obs, info = env.reset(seed=0)
    assert obs["pixels"].shape == (240, 424, 3) and obs["pixels"].dtype == np.uint8
    assert obs["agent_pos"].shape == (22,)
    assert isinstance(info["is_success"], bool) and info["instruction"]
    assert env.spec.max_episode_steps >= env.unwrapped.episode_frames
    env.close()


@pytest.mark.parametrize("task,seed,index", [("push_box", 0, 2), ("pick_place_cube", 1, 1)])
def test_replayed_scripted_actions_give_the_clis_episode(task, seed, index, tmp_path):
    actions, states, line = h2r.reference_episode(task, "scripted", seed, index)
    assert line == cli_episode(task, seed, index, tmp_path / "cli"), "the reference loop is not the CLI's"
    ref = json.loads(line)
    env = gymnasium.make(h2r.env_id(task))
    obs, _ = env.reset(seed=seed, options={"index": index})
    assert np.array_equal(obs["agent_pos"], states[0])
    for k, a in enumerate(actions):
        obs, reward, terminated, truncated, info = env.step(np.array(a))
        assert not terminated, info
        if k + 1 < len(states):
            assert np.array_equal(obs["agent_pos"], states[k + 1]), f"frame {k + 1}: the TCP trace differs"
    assert info["frame"] == ref["frames"]
    assert info["is_success"] == ref["success"] and info["success_once"] == ref["success_once"]
    assert reward == float(ref["success"])


class ServedPolicy:
    """A Python policy object: the openpi client of an `h2r serve` server, fed from gymnasium
    observations, executing each chunk as the harness does."""

    def __init__(self, url):
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        self.client = WebsocketClientPolicy(host=url)
        self.queue = []
        self.start = None

    def reset(self, info):
        self.queue = []
        self.start = {"h2r/noise_seed": int(info["noise_seed"]), "prompt": info["instruction"]}
        self.prompt = info["instruction"]

    def act(self, obs, frame):
        if not self.queue:
            s = obs["agent_pos"]
            request = {
                "observation/image": obs["pixels"],
                "observation/state": s[:8],
                "observation/joint_position": s[8:15],
                "observation/joint_velocity": s[15:22],
                "prompt": self.prompt,
                "h2r/episode_start": self.start is not None,
                "h2r/frame": frame,
            }
            if self.start is not None:
                request.update(self.start)
                self.start = None
            self.queue = list(np.asarray(self.client.infer(request)["actions"]))
        return self.queue.pop(0)


def serve(args):
    proc = subprocess.Popen([str(H2R), "serve", "--port", "0", *args], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if "on ws://" in line:
            return proc, "ws://" + line.split("on ws://")[1].split()[0]
    proc.kill()
    raise RuntimeError("h2r serve did not start")


def test_a_learned_policy_driven_from_python_gives_the_clis_episode(tmp_path):
    pytest.importorskip("openpi_client")
    ck = str(ROOT / "assets/checkpoints/dp_cpu")
    task, seed, index = "push_plate", 0, 0
    actions, _states, line = h2r.reference_episode(task, "dp", seed, index, checkpoint=ck)
    cli = tmp_path / "cli"
    subprocess.run([str(H2R), "eval", "--task", task, "--seed", str(seed), "--episodes", "1", "--policy", "dp",
                    "--checkpoint", ck, "--out", str(cli)], check=True, capture_output=True)
    assert line == (cli / "episodes.jsonl").read_text().splitlines()[0], "the reference loop is not the CLI's"
    ref = json.loads(line)
    proc, url = serve(["--policy", "dp", "--checkpoint", ck])
    try:
        policy = ServedPolicy(url)
        env = gymnasium.make(h2r.env_id(task))
        obs, info = env.reset(seed=seed, options={"index": index})
        policy.reset(info)
        for k in range(ref["frames"]):
            a = policy.act(obs, k)
            assert np.array_equal(a, actions[k]), f"frame {k}: the action differs from the in-process one"
            obs, _, terminated, truncated, info = env.step(a)
            assert not terminated
        assert info["is_success"] == ref["success"]
    finally:
        proc.kill()


def test_the_vector_env_steps_8_environments_as_8_single_ones():
    venv = gymnasium.make_vec("h2r/PushBox-v0", num_envs=8, vectorization_mode="vector_entry_point")
    obs, _ = venv.reset(seed=3)
    assert obs["pixels"].shape == (8, 240, 424, 3) and obs["agent_pos"].shape == (8, 22)
    singles = [gymnasium.make("h2r/PushBox-v0") for _ in range(8)]
    single_obs = [e.reset(seed=3, options={"index": k})[0] for k, e in enumerate(singles)]
    for k in range(8):
        assert np.array_equal(obs["agent_pos"][k], single_obs[k]["agent_pos"])
    hold = obs["agent_pos"][:, :8].copy()
    hold[:, 2] += 0.02
    for _ in range(5):
        obs, rewards, terminated, truncated, infos = venv.step(hold)
        for k, e in enumerate(singles):
            o, *_ = e.step(hold[k])
            assert np.array_equal(obs["agent_pos"][k], o["agent_pos"])
            assert np.array_equal(obs["pixels"][k], o["pixels"])
    assert infos["is_success"].shape == (8,) and not terminated.any()
    venv.close()


def test_the_human_demonstration_is_exposed():
    env = gymnasium.make("h2r/PushBox-v0")
    env.reset(seed=0)
    video, fps, length = env.unwrapped.human_video(every=4)
    assert fps == 30 and video.shape[1:] == (240, 424, 3) and video.dtype == np.uint8
    assert video.shape[0] == len(range(0, length, 4)) + (0 if (length - 1) % 4 == 0 else 1)
    assert video.std() > 1


def test_bad_input_is_a_clear_exception():
    with pytest.raises(ValueError, match="juggle"):
        h2r.H2REnv("juggle")
    with pytest.raises(ValueError, match="axis"):
        gymnasium.make("h2r/PushBox-v0", axis="sideways")
    env = gymnasium.make("h2r/PushBox-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="8 values"):
        env.unwrapped.step(np.zeros(7))
    with pytest.raises(ValueError, match="glyph"):
        h2r.H2REnv("push_box", glyph="H")
