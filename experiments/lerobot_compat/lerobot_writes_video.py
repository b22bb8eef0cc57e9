"""lerobot 0.3.3 writes a video dataset (its default codec) that favla's reader must read frame for frame."""
import sys, shutil, numpy as np, torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
root = sys.argv[1]
shutil.rmtree(root, ignore_errors=True)
feats = {"observation.images.cam_high": {"dtype": "video", "shape": (48, 64, 3), "names": ["height", "width", "channels"]},
         "observation.state": {"dtype": "float32", "shape": (14,), "names": None},
         "action": {"dtype": "float32", "shape": (14,), "names": None},
         "observation.effort": {"dtype": "float32", "shape": (6,), "names": None}}
ds = LeRobotDataset.create("local/aloha_like", fps=30, root=root, features=feats, use_videos=True)
rng = np.random.default_rng(0)
for ep in range(2):
    for t in range(12 + ep):
        img = np.zeros((48, 64, 3), np.uint8); img[..., 0] = 20 * t; img[8:20, 4 * t:4 * t + 10, 1] = 255
        ds.add_frame({"observation.images.cam_high": img, "observation.state": rng.normal(size=14).astype(np.float32),
                      "action": rng.normal(size=14).astype(np.float32), "observation.effort": rng.normal(size=6).astype(np.float32)},
                     task="fold the towel")
    ds.save_episode()
r = LeRobotDataset("local/aloha_like", root=root, video_backend="pyav")
frames = np.stack([(r[i]["observation.images.cam_high"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for i in range(len(r))])
np.save(root + "_lerobot_frames.npy", frames)
print("written", len(r), "frames; codec", r.meta.info["features"]["observation.images.cam_high"].get("info", {}).get("video.codec"))
