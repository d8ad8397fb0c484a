"""h2r: the Human2Robot tasks of the h2r harness as gymnasium 1.x environments.

    import gymnasium, h2r
    env = gymnasium.make("h2r/PickPlaceCube-v0", axis="seen", render_mode="rgb_array")
    obs, info = env.reset(seed=0, options={"index": 3})   # episode 3 of `h2r eval --seed 0`

One environment id per bundled task (`h2r/<TaskInCamelCase>-v0`), each with a native vector env
(`gymnasium.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")`) whose environments
step on worker threads in Rust. Observations, actions and the episode numbering are documented in
`h2r.env.H2REnv`.
"""

import gymnasium

from h2r import _h2r
from h2r.env import H2REnv, H2RVectorEnv, env_id

__all__ = ["H2REnv", "H2RVectorEnv", "env_id", "TASKS", "reference_episode"]
__version__ = _h2r.__version__

TASKS = tuple(_h2r.tasks())
reference_episode = _h2r.reference_episode

for _task in TASKS:
    _id = env_id(_task)
    if _id not in gymnasium.registry:
        gymnasium.register(
            id=_id,
            entry_point="h2r.env:H2REnv",
            vector_entry_point="h2r.env:H2RVectorEnv",
            max_episode_steps=_h2r.task_max_frames(_task),
            kwargs={"task": _task},
        )
