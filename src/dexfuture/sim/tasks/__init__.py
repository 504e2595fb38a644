"""The embedded task suite: registered tasks (import registers them)."""

from dexfuture.sim.tasks import cut as _cut  # noqa: F401
from dexfuture.sim.tasks import pour as _pour  # noqa: F401
from dexfuture.sim.tasks import shear as _shear  # noqa: F401
from dexfuture.sim.tasks import stir as _stir  # noqa: F401
from dexfuture.sim.tasks import wipe as _wipe  # noqa: F401
from dexfuture.sim.tasks.base import TaskSpec, demo_split, get_task, register_task, registered_tasks

__all__ = ["TaskSpec", "demo_split", "get_task", "register_task", "registered_tasks"]
