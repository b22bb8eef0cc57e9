"""Task specifications (one module per task; each module's docstring states its physics and rules).

| task | held object | success | failures (besides timeout) | episode limit |
| --- | --- | --- | --- | --- |
| usb  | plug (weld) | tip at full 12 mm depth in a 0.4 mm-clearance slot | released_early | 300 frames |
| gear | gear (weld) | seated on the pillar and meshed (yaw within 9 deg) | safety_stop (> 30 N), released_early | 300 |
| box  | none (pusher pad) | upright (80-100 deg), still, not touched | damage (> 25 N), slipped, dropped | 300 |
| wipe | eraser (weld) | >= 90 % of inked cells erased (normal force in [3, 15] N) | released_early | 360 |

Variants for all: ``default``, ``color`` (unseen colours), ``size`` (scaled parts), ``rotation`` (wider yaw range).
"""

from __future__ import annotations

import importlib

TASK_NAMES = ("usb", "gear", "box", "wipe")


def get_spec(name: str):
    """The :class:`sim_tasks.core.TaskSpec` of task ``name``."""
    if name not in TASK_NAMES:
        raise ValueError(f"task={name!r} unknown; expected one of {TASK_NAMES}")
    return importlib.import_module(f"sim_tasks.tasks.{name}").SPEC
