"""Hand embodiments: descriptions (:class:`Hand`) registered by name, and their MjSpec builders."""

from dexfuture.sim.hands import mano as _mano  # noqa: F401  (registers "mano")
from dexfuture.spec.hands import SIDES, TIP_ORDER, Hand, get_hand, register_hand, registered_hands

__all__ = ["SIDES", "TIP_ORDER", "Hand", "get_hand", "register_hand", "registered_hands"]
