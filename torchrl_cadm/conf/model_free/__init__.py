"""The configuration of a PPO run (``model_free.yaml``), in a package of its own so that the PPO recipe's hydra
config does not see the model-based config groups (its ``method`` is a plain key)."""
