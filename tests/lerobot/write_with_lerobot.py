"""Write a small LeRobot v3.0 dataset with LeRobot's own writer (`ledataset`, the standalone copy of
lerobot's dataset module): run by tests/cache/test_lerobot.py with an interpreter that has it installed.

usage: python write_with_lerobot.py OUT EPISODES FRAMES SEED
Frames are drawn from a seeded generator (smooth images, so the lossy video keeps them close), actions
and states from the same; the arrays go to OUT/../written.npz so the test can compare.
"""

import sys
from pathlib import Path

import numpy as np
from ledataset.datasets.lerobot_dataset import LeRobotDataset

out, episodes, frames, seed = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
rng = np.random.default_rng(seed)
features = {
    "observation.image": {"dtype": "video", "shape": (64, 64, 3), "names": ["height", "width", "channels"]},
    "observation.state": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
    "action": {"dtype": "float32", "shape": (2,), "names": ["dx", "dy"]},
}
ds = LeRobotDataset.create(repo_id="thinkjepa/test", fps=10, features=features, root=out, use_videos=True,
                           image_writer_threads=0)
written = {"image": [], "state": [], "action": [], "task": []}
yy, xx = np.mgrid[0:64, 0:64]
for e in range(episodes):
    task = f"push the block {['left', 'right'][e % 2]}"
    for t in range(frames):
        cx, cy = 16 + 32 * t / frames, 20 + 10 * e
        img = (np.stack([np.clip(255 - 3 * np.hypot(xx - cx, yy - cy), 0, 255), np.full((64, 64), 40.0 * e + 40),
                         (xx * 4) % 256], -1)).astype(np.uint8)
        state, action = rng.normal(size=3).astype(np.float32), rng.uniform(-1, 1, 2).astype(np.float32)
        ds.add_frame({"observation.image": img, "observation.state": state, "action": action, "task": task})
        for k, v in (("image", img), ("state", state), ("action", action)):
            written[k].append(v)
    ds.save_episode()
    written["task"].append(task)
ds.finalize()
np.savez(out.parent / "written.npz", **{k: np.asarray(v) for k, v in written.items()})
