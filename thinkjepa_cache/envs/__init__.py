"""Gymnasium environments of our own, registered under `thinkjepa/` when this package is imported.

`thinkjepa/Pusher-v0` (envs/pusher.py) is the default of `collect` and `plan`: no download needed.
`thinkjepa/PushT-v0` (envs/pusht.py) is gym-pusht's PushT, given a goal image from outside (GoalImage).
`thinkjepa/PandaReach-v0` (envs/panda.py) is panda-gym's PandaReach, the same way.
Any other Gymnasium environment with image observations works the same way (docs/planning.md).
"""

from __future__ import annotations

import gymnasium as gym

PUSHER = "thinkjepa/Pusher-v0"
PUSHT = "thinkjepa/PushT-v0"  # gym-pusht's PushT made plannable (envs/pusht.py; pip install gym-pusht)
PANDA = "thinkjepa/PandaReach-v0"  # panda-gym's PandaReach made plannable (envs/panda.py; pip install panda-gym)

if PUSHER not in gym.registry:
    gym.register(id=PUSHER, entry_point="thinkjepa_cache.envs.pusher:PusherEnv", max_episode_steps=40)
if PUSHT not in gym.registry:
    gym.register(id=PUSHT, entry_point="thinkjepa_cache.envs.pusht:make_pusht", max_episode_steps=40)
if PANDA not in gym.registry:
    gym.register(id=PANDA, entry_point="thinkjepa_cache.envs.panda:make_panda_reach", max_episode_steps=40)
