"""What the command-line tools share: the ``--variant`` flag, the check that a (task, variant) can run, and a
positive-integer argument type. Kept apart from ``sim_tasks.core`` so that the simulator's core imports neither the
task modules nor the experts."""

from __future__ import annotations

from sim_tasks.core import VARIANTS, positive_int  # noqa: F401 -- re-exported for the CLIs


def add_variant_argument(parser) -> None:
    """``--variant`` for the CLIs that build one scene (collect, view, evaluate)."""
    parser.add_argument("--variant", default="default", choices=VARIANTS,
                        help="scene variant: default (the training distribution), a generalization shift, or "
                             "disturb (default plus one disturbance in contact)")


def scene_error(task: str, variant: str = "default", *, expert: bool = False) -> str | None:
    """Why (task, variant) cannot run, as one line for a CLI's ``parser.error``, or None: a variant the task does
    not define or, with ``expert``, a task without a scripted expert (``sim_tasks.experts``)."""
    from sim_tasks.tasks import get_spec

    variants = get_spec(task).variants
    if variant not in variants:
        return f"--variant {variant}: task {task!r} defines {list(variants)}"
    if expert:
        from sim_tasks.experts import expert_tasks

        if task not in expert_tasks():
            return f"--task {task}: no scripted expert (sim_tasks.experts has {list(expert_tasks())})"
    return None
