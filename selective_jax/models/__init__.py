"""The networks of the paper: family configs (``config``), Flax modules (``raft``, ``igev``),
the official code's names and outputs (``official``) and the registry (``registry``).
``python -m selective_jax.models`` prints every registered model."""

from selective_jax.models.config import IGEVConfig, RAFTConfig
from selective_jax.models.registry import MODELS, ModelSpec, get_model_spec

__all__ = ["IGEVConfig", "MODELS", "ModelSpec", "RAFTConfig", "get_model_spec"]
