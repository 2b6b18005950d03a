"""torchrl_cadm: Context-aware Dynamics Models (CaDM) and their baselines as TorchRL components."""

__version__ = "0.1.0"
