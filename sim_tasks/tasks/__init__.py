"""Task specifications (one module per task)."""

from __future__ import annotations

import importlib

TASK_NAMES = ("usb", "gear", "box", "wipe")


def get_spec(name: str):
    """The :class:`sim_tasks.core.TaskSpec` of task ``name``."""
    if name not in TASK_NAMES:
        raise ValueError(f"task={name!r} unknown; expected one of {TASK_NAMES}")
    return importlib.import_module(f"sim_tasks.tasks.{name}").SPEC
