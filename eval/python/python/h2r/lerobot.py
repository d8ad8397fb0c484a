"""LeRobot's view of the h2r environments: an `EnvConfig` registered as `h2r`, so that the
unmodified `lerobot-eval` evaluates a LeRobot policy on any h2r task:

    lerobot-eval --env.type=h2r --env.discover_packages_path=h2r --env.task=PushBox-v0 \\
        --env.axis=seen --policy.path=DIR --eval.n_episodes=10 --eval.batch_size=1

(lerobot 0.4.x; with 0.6 on Python 3.12, `pip install eval/python/lerobot_env_h2r` is found without
the flag). `--env.discover_packages_path=h2r` imports this module, which registers the config; the
gymnasium ids are registered by `import h2r`. lerobot-eval resets episode k with seed `--seed` + k
(default 1000 + k), which is episode 0 of `h2r eval --seed 1000+k`. Observations map to
`observation.image` (the robot camera, 240 × 424) and `observation.state` (the 22 values of
`agent_pos`); the action is the 8-value absolute TCP target and gripper command.
"""

import importlib.util

if importlib.util.find_spec("lerobot") is not None:
    from dataclasses import dataclass, field

    from lerobot.configs.types import FeatureType, PolicyFeature  # 0.4.x has no lerobot/configs/__init__.py
    from lerobot.envs.configs import EnvConfig
    from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

    import h2r
    from h2r import _h2r
    from h2r.env import STATE_DIM

    def _features():
        return {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(8,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
            "pixels": PolicyFeature(type=FeatureType.VISUAL, shape=(240, 424, 3)),
        }

    @EnvConfig.register_subclass("h2r")
    @dataclass
    class H2REnvConfig(EnvConfig):
        """`--env.task` is the gymnasium id without its `h2r/` namespace (`PushBox-v0`)."""

        task: str | None = "PushBox-v0"
        fps: int = 30
        axis: str = "seen"
        glyph: str | None = None
        episode_length: int | None = None
        render_mode: str = "rgb_array"
        features: dict = field(default_factory=_features)
        features_map: dict = field(
            default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE, "pixels": OBS_IMAGE}
        )

        @property
        def package_name(self):
            return "h2r"

        @property
        def gym_kwargs(self):
            kwargs = {"axis": self.axis, "render_mode": self.render_mode, "glyph": self.glyph}
            if self.episode_length is not None:
                kwargs["max_episode_steps"] = self.episode_length
            return kwargs

    __all__ = ["H2REnvConfig"]
