"""Demo generators of the embedded task suite (import registers them), keyed by task name."""

from dexfuture.data.demos.tasks import cut as _cut  # noqa: F401
from dexfuture.data.demos.tasks import pour as _pour  # noqa: F401
from dexfuture.data.demos.tasks import shear as _shear  # noqa: F401
from dexfuture.data.demos.tasks import stir as _stir  # noqa: F401
from dexfuture.data.demos.tasks import wipe as _wipe  # noqa: F401
from dexfuture.data.demos.tasks.base import TaskGenerator, get_generator, register_generator, registered_generators

__all__ = ["TaskGenerator", "get_generator", "register_generator", "registered_generators"]
