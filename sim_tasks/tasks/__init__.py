"""Task specifications (one module per task; each module's docstring states its physics and rules).

| task | held object | success | failures (besides timeout) | episode limit |
| --- | --- | --- | --- | --- |
| usb  | plug (weld) | tip at full 12 mm depth in a 0.4 mm-clearance slot | released_early | 300 frames |
| gear | gear (weld) | seated on the pillar and meshed (yaw within 9 deg) | safety_stop (> 30 N), released_early | 300 |
| box  | none (pusher pad) | upright (80-100 deg), still, not touched | damage (> 25 N), slipped, dropped | 300 |
| wipe | eraser (weld) | >= 90 % of inked cells erased (normal force in [3, 15] N) | released_early | 360 |

Variants for all four: ``default``, ``color`` (unseen colours), ``size`` (scaled parts), ``rotation`` (wider yaw
range), ``disturb`` (the default scene plus the module's ``DISTURBANCE``, a :class:`sim_tasks.core.Disturbance`,
after first contact: a push on the plug / gear / box, a step of the board's height).

Adding a task ``peg``:

1. ``sim_tasks/tasks/peg.py`` with ``SPEC = core.TaskSpec(...)`` (its docstring says what each field must be:
   the scene from ``robot.scene_xml``, ``sample_init``'s keys, the ``grasp`` weld of a held object, ``evaluate``'s
   view); put ``"peg"`` in :data:`TASK_NAMES`.
2. A scripted expert (a ``sim_tasks.experts.Expert`` subclass) in ``sim_tasks.experts._EXPERTS``: ``collect``
   and ``view`` need it. ``python -m sim_tasks.view --task peg --out peg.gif`` shows an episode.
3. To train: ``"peg"`` in ``favla.training.config.Task`` (the configs registry then has ``peg``, ``peg_pi0``, ...;
   a test checks that it lists :data:`TASK_NAMES`); optional per-task presets in ``configs/__init__.py``
   (demonstration count, label sigma) fall back to defaults.
4. ``tests/test_sim_mjx.py``'s ``CONTACT`` table gives each task the contact frames its MJX check compares.
"""

from __future__ import annotations

import importlib

TASK_NAMES = ("usb", "gear", "box", "wipe")


def get_spec(name: str):
    """The :class:`sim_tasks.core.TaskSpec` of task ``name``."""
    if name not in TASK_NAMES:
        raise ValueError(f"task={name!r} unknown; expected one of {TASK_NAMES}")
    return importlib.import_module(f"sim_tasks.tasks.{name}").SPEC
