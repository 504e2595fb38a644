"""The batched tracking env (:class:`TrackingEnv`, a :class:`dexfuture.spec.vec_env.VecEnv`) and its parts."""

from dexfuture.sim.env.config import EnvConfig
from dexfuture.sim.env.episodes import EpisodeData, EpisodeSampler, ReferenceBank, load_episodes
from dexfuture.sim.env.tracking import TrackingEnv

__all__ = ["EnvConfig", "EpisodeData", "EpisodeSampler", "ReferenceBank", "TrackingEnv", "load_episodes"]
