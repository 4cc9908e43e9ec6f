"""Gymnasium environments of our own, registered under `thinkjepa/` when this package is imported.

`thinkjepa/Pusher-v0` (envs/pusher.py) is the default of `collect` and `plan`: no download needed.
Any other Gymnasium environment with image observations works the same way (docs/planning.md).
"""

from __future__ import annotations

import gymnasium as gym

PUSHER = "thinkjepa/Pusher-v0"

if PUSHER not in gym.registry:
    gym.register(id=PUSHER, entry_point="thinkjepa_cache.envs.pusher:PusherEnv", max_episode_steps=40)
