"""LeRobot ≥ 0.6 imports this distribution by its name; it registers `--env.type=h2r` (h2r.lerobot)."""

import h2r.lerobot  # noqa: F401
from h2r.lerobot import *  # noqa: F401,F403
