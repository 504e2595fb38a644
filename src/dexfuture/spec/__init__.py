"""Constants and layouts every layer shares: the hand topology, the observation, action and target layouts.

Nothing here imports MuJoCo, PyTorch or any other part of dexfuture except :mod:`dexfuture.geometry`.
"""
