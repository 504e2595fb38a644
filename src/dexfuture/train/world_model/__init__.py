"""Training the DexWM-style world model: recorded transitions, the trainer, rollout errors."""
