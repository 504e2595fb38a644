"""Low-level target-conditioned policies (registered by arch name)."""

from dexfuture.models.policy import linktf as _linktf  # noqa: F401
from dexfuture.models.policy import mlp as _mlp  # noqa: F401
from dexfuture.models.policy.base import ActorCritic, PolicyConfig, make_policy, register_arch

__all__ = ["ActorCritic", "PolicyConfig", "make_policy", "register_arch"]
