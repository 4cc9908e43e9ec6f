"""Open a dataset with LeRobot's own reader (`ledataset`) and print what it read, as JSON: run by
tests/cache/test_lerobot.py with an interpreter that has it installed (usage: python read_with_lerobot.py ROOT).

Frames are not decoded here: LeRobot decodes video through torchcodec or torchvision, neither of which
loads beside the CPU torch here; its metadata, episode index and Parquet frames are what it reads."""

import json
import sys
from pathlib import Path

from ledataset.datasets.lerobot_dataset import LeRobotDataset

root = Path(sys.argv[1])
ds = LeRobotDataset("thinkjepa/test", root=root, download_videos=False)
table = ds.hf_dataset.data  # the Arrow table its loader read (its torch formatting needs torchvision)
print(json.dumps({
    "fps": ds.fps, "episodes": ds.meta.total_episodes, "frames": ds.meta.total_frames, "video_keys": ds.meta.video_keys,
    "tasks": list(ds.meta.tasks.index), "action": table.column("action").to_pylist(),
    "episode_index": table.column("episode_index").to_pylist(),
    "from_timestamp": [float(x) for x in ds.meta.episodes[f"videos/{ds.meta.video_keys[0]}/from_timestamp"]],
}))
