"""favla's reader on the video dataset ``lerobot_writes_video.py`` wrote: frames equal to LeRobot's own decode.

    python experiments/lerobot_compat/favla_reads_lerobot_video.py /tmp/lrcheck/aloha   # in favla's venv
"""
import sys

import numpy as np

from favla.data.lerobot import DatasetKeys, LeRobotDataset

root = sys.argv[1]
keys = DatasetKeys.from_dict({"images": {"head": "observation.images.cam_high"}, "state": "observation.state[0:7]",
                              "action": "action[0:7]", "force": "observation.effort", "force_count": None})
ds = LeRobotDataset(root, keys=keys)
ref = np.load(root + "_lerobot_frames.npy")
ours = np.concatenate([ds.episode(e).images["head"] for e in range(ds.num_episodes)])
diff = int(np.abs(ours.astype(int) - ref).max())
print(ds.version, ds.video_cameras, ours.shape, "max abs difference from LeRobot's decode:", diff)
assert diff == 0
