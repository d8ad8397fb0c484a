"""gymnasium environments over the harness's step-wise environment (`h2r._h2r`).

**Episodes.** `reset(seed=S, options={"index": i})` starts episode `i` of the episode set that
`h2r eval --task TASK --axis AXIS --seed S` runs, so Python and the command line run the same scene
(and, for the same actions, the same physics). Without `options`, the index is 0; without a seed,
the previous seed and the next index.

**Observation** (a dict):
- `pixels`: uint8 `[240, 424, 3]`, the robot camera (channel last);
- `agent_pos`: float64 `[22]`: the TCP x, y, z (m, robot base frame), its quaternion w, x, y, z,
  the measured gripper closure in [0, 1], then the 7 joint positions (rad) and the 7 joint
  velocities (rad/s).

**Action**: float64 `[8]`, an absolute TCP target in the robot base frame — x, y, z (m), a unit
quaternion w, x, y, z — and the gripper command in [0, 1] (0 open, 1 closed), held for one control
frame (30 Hz).

**Reward** 1 while the task's goal holds, else 0. `terminated` is true only when the simulation
failed (`info["failure"]`, e.g. `physics_unstable`); `truncated` at the episode's time limit.
`info` always has `is_success` (the goal holds now, which is what `h2r eval` scores at the end),
`success_once` and `frame`; `reset`'s info also has `instruction` (the held-out paraphrase an
in-process policy reads) and `noise_seed` (an opaque per-episode seed for a policy's own
randomness). `env.unwrapped.human_video(every=1)` gives the episode's human demonstration, uint8
`[T, 240, 424, 3]`, before the first step.
"""

import numpy as np
import gymnasium
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from h2r import _h2r

STATE_DIM = 22
ACTION_LOW = np.array([-1.0, -1.0, -0.5, -1.0, -1.0, -1.0, -1.0, 0.0])
ACTION_HIGH = np.array([1.0, 1.0, 1.5, 1.0, 1.0, 1.0, 1.0, 1.0])


def env_id(task):
    """`pick_place_cube` -> `h2r/PickPlaceCube-v0`."""
    return "h2r/" + "".join(p.capitalize() for p in task.split("_")) + "-v0"


def _spaces(height, width):
    obs = spaces.Dict(
        {
            "pixels": spaces.Box(0, 255, (height, width, 3), np.uint8),
            "agent_pos": spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float64),
        }
    )
    return obs, spaces.Box(ACTION_LOW, ACTION_HIGH, (8,), np.float64)


def _obs(pixels, state, shape):
    h, w = shape
    img = np.frombuffer(pixels, np.uint8).reshape(h, w, 3) if pixels is not None else np.zeros((h, w, 3), np.uint8)
    return {"pixels": img, "agent_pos": np.asarray(state, np.float64)}


class H2REnv(gymnasium.Env):
    """One h2r task on one axis (`seen`, `appearance`, `position`, `instance`, `background`,
    `combination`, `brand_new`); see the module docstring for the spaces and the episode numbering."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, task, axis="seen", render_mode=None, glyph=None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: h2r renders rgb_array only")
        self.render_mode = render_mode
        self._env = _h2r.Env(task, axis, True, glyph)
        self.task = task
        self.axis = axis
        self._shape = self._env.image_shape
        self.observation_space, self.action_space = _spaces(*self._shape)
        self.metadata = dict(self.metadata, render_fps=self._env.control_hz)
        self._seed, self._index = 0, -1
        self._last = None
        self._frame = 0
        self.task_description = ""

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        if seed is not None:
            self._seed = int(seed)
        if "index" in options:
            self._index = int(options["index"])
        elif seed is not None:
            self._index = 0
        else:
            self._index += 1
        if self._index < 0:
            raise ValueError(f"options['index'] {self._index} is negative")
        pixels, state = self._env.reset(self._seed, self._index)
        self._frame = 0
        self._last = _obs(pixels, state, self._shape)
        self.task_description = self._env.instruction()
        info = {
            "is_success": False,
            "success_once": False,
            "frame": 0,
            "instruction": self.task_description,
            # uint64: vector envs stack info values into arrays, and the seed may not fit an int64.
            "noise_seed": np.uint64(self._env.noise_seed()),
            "seed": self._seed,
            "index": self._index,
        }
        return self._last, info

    def step(self, action):
        a = np.asarray(action, np.float64).reshape(-1)
        pixels, state, success, once, truncated, failure = self._env.step(a.tolist())
        self._last = _obs(pixels, state, self._shape) if state else self._last
        self._frame += 1
        info = {"is_success": bool(success), "success_once": bool(once), "frame": self._frame}
        if failure is not None:
            info["failure"] = failure
        return self._last, float(success), failure is not None, bool(truncated), info

    def render(self):
        return None if self._last is None else self._last["pixels"]

    def human_video(self, every=1):
        frames, fps, length = self._env.human_video(every)
        h, w = self._shape
        return np.stack([np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in frames]), fps, length

    @property
    def task_name(self):
        return self._env.task

    @property
    def episode_frames(self):
        return self._env.episode_frames()

    def episode_spec_json(self):
        """The episode's spec (privileged; for records and comparisons, not for policies)."""
        return self._env.episode_spec_json()


class H2RVectorEnv(VectorEnv):
    """`num_envs` environments of one task stepped together on worker threads in Rust, with
    gymnasium's next-step autoreset. `reset(seed=S)` starts environment k on episode k of seed S;
    each autoreset takes the next episode not yet started (k + num_envs, k + 2·num_envs, ...), so
    the environments walk the episode set `h2r eval --seed S` runs."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, task, num_envs=1, axis="seen", render_mode=None, glyph=None, **_ignored):
        self.num_envs = int(num_envs)
        self._vec = _h2r.VecEnv(task, self.num_envs, axis, True, glyph)
        probe = _h2r.Env(task, axis, False, glyph)
        self._shape = probe.image_shape
        self.render_mode = render_mode
        self.single_observation_space, self.single_action_space = _spaces(*self._shape)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._seed = 0
        self._next_index = 0
        self._indices = [0] * self.num_envs
        self._needs_reset = [False] * self.num_envs
        self._obs = [None] * self.num_envs

    def _stack(self):
        return {
            "pixels": np.stack([o["pixels"] for o in self._obs]),
            "agent_pos": np.stack([o["agent_pos"] for o in self._obs]),
        }

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self._seed = int(seed[0] if isinstance(seed, (list, tuple)) else seed)
        self._indices = list(range(self.num_envs))
        self._next_index = self.num_envs
        out = self._vec.reset([self._seed] * self.num_envs, self._indices)
        self._obs = [_obs(p, s, self._shape) for p, s in out]
        self._needs_reset = [False] * self.num_envs
        infos = {"is_success": np.zeros(self.num_envs, bool), "_is_success": np.ones(self.num_envs, bool)}
        return self._stack(), infos

    def step(self, actions):
        actions = np.asarray(actions, np.float64).reshape(self.num_envs, 8)
        # Next-step autoreset: an environment that ended last step starts its next episode now.
        seeds, idx = [None] * self.num_envs, list(self._indices)
        for k in range(self.num_envs):
            if self._needs_reset[k]:
                seeds[k], idx[k] = self._seed, self._next_index
                self._indices[k] = self._next_index
                self._next_index += 1
        if any(s is not None for s in seeds):
            for k, o in enumerate(self._vec.reset(seeds, idx)):
                if o is not None:
                    self._obs[k] = _obs(o[0], o[1], self._shape)
        stepped = self._vec.step([None if self._needs_reset[k] else actions[k].tolist() for k in range(self.num_envs)])
        rewards = np.zeros(self.num_envs)
        terminated = np.zeros(self.num_envs, bool)
        truncated = np.zeros(self.num_envs, bool)
        success = np.zeros(self.num_envs, bool)
        for k, r in enumerate(stepped):
            if r is None:
                self._needs_reset[k] = False
                continue
            pixels, state, ok, _once, trunc, failure = r
            if state:
                self._obs[k] = _obs(pixels, state, self._shape)
            success[k], rewards[k] = ok, float(ok)
            terminated[k], truncated[k] = failure is not None, trunc
            self._needs_reset[k] = bool(terminated[k] or truncated[k])
        infos = {"is_success": success, "_is_success": np.ones(self.num_envs, bool)}
        return self._stack(), rewards, terminated, truncated, infos

    def render(self):
        return tuple(o["pixels"] for o in self._obs)
