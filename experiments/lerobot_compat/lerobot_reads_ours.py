"""Load a sim_tasks.collect dataset with the real lerobot 0.3.3 LeRobotDataset: every frame, images, delta_timestamps."""
import sys, numpy as np, torch, lerobot
from lerobot.datasets.lerobot_dataset import LeRobotDataset
root = sys.argv[1]
ds = LeRobotDataset("local/favla_gear", root=root)
print("lerobot", lerobot.__version__ if hasattr(lerobot, "__version__") else "?", "frames", len(ds), "episodes", ds.num_episodes)
for i in range(len(ds)):
    item = ds[i]
    img = item["observation.images.head"]
    assert img.shape == (3, 32, 32) and img.dtype == torch.float32 and 0 <= img.min() and img.max() <= 1, img.shape
    assert item["observation.force"].shape == (7, 6) and item["observation.state"].shape == (7,)
print("item keys", sorted(k for k in item if not k.startswith("task")), "task", item["task"])
fps = ds.fps
dt = {"observation.images.wrist": [-1 / fps, 0.0], "action": [k / fps for k in range(8)], "observation.force": [-2 / fps, -1 / fps, 0.0]}
dsd = LeRobotDataset("local/favla_gear", root=root, delta_timestamps=dt)
item = dsd[5]
print("delta_timestamps shapes", {k: tuple(item[k].shape) for k in dt}, "pads", {k: item[k + "_is_pad"].tolist() for k in dt})
assert item["action"].shape == (8, 7) and item["observation.images.wrist"].shape == (2, 3, 32, 32)
ref = ds[4]
assert torch.equal(item["observation.images.wrist"][0], ref["observation.images.wrist"])
assert torch.equal(item["action"][3], ds[8]["action"])
print("OK")
