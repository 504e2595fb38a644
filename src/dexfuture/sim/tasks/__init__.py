"""The embedded task suite: registered tasks (import registers them)."""

from dexfuture.sim.tasks import cut as _cut  # noqa: F401
from dexfuture.sim.tasks.base import TaskSpec, demo_split, get_task, register_task, registered_tasks

__all__ = ["TaskSpec", "demo_split", "get_task", "register_task", "registered_tasks"]
