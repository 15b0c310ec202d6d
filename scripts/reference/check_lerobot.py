# Loads a `cathnav export lerobot` folder with LeRobot itself and prints what it sees.
# Usage: python scripts/reference/check_lerobot.py EXPORT_DIR  (needs `pip install lerobot`,
# about 6 GB with its torch; kept out of the project venv on purpose).
import sys
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("cathnav/sim", root=sys.argv[1])
print("episodes", ds.num_episodes, "frames", ds.num_frames, "fps", ds.fps)
print("features", sorted(ds.features))
item = ds[0]
print({k: (tuple(v.shape) if hasattr(v, "shape") else v) for k, v in item.items()})
last = ds[len(ds) - 1]
print("last episode_index", int(last["episode_index"]), "task", last["task"])
