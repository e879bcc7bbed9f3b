"""Selective-Stereo in JAX/Flax: the paper's networks as compositions of one set of parts.

The public API::

    import selective_jax as sj

    sj.MODELS                                   # every registered network (python -m selective_jax.models)
    spec = sj.get_model_spec("selective_raft")  # a network: its config preset, module, official names
    config = spec.config(n_gru_layers=2)        # a frozen sj.RAFTConfig / sj.IGEVConfig
    model = spec.build(config)                  # a flax.linen module (sj.RAFTStereo / sj.IGEVStereo)

    loaded = sj.load_model("sceneflow.pth")     # any checkpoint kind; the model told from its keys
    predictor = sj.load_predictor("sceneflow.msgpack", iters=32)
    predictor.predict(left_rgb, right_rgb).disparity

Parts live in :mod:`selective_jax.parts`, the official code's names in
:mod:`selective_jax.models.official`; errors a user can fix are :class:`UserError`.
"""

import importlib

# Name -> the module that defines it, imported on first use: ``selective_jax.data`` (and a
# data-loader worker) need not load the models, and the models need not load torch.
_API = {
    "CheckpointError": "errors", "ConfigError": "errors", "DatasetError": "errors", "UserError": "errors",
    "convert_state_dict": "convert", "load_checkpoint": "convert", "save_checkpoint": "convert",
    "Forward": "inference", "LoadedModel": "inference", "load_model": "inference",
    "pad_to_multiple": "inference", "unpad": "inference",
    "IGEVConfig": "models.config", "RAFTConfig": "models.config",
    "IGEVStereo": "models.igev", "RAFTStereo": "models.raft",
    "MODELS": "models.registry", "ModelSpec": "models.registry", "get_model_spec": "models.registry",
    "Prediction": "predict", "Predictor": "predict", "load_predictor": "predict",
}
__all__ = sorted(_API)


def __getattr__(name: str):
    if name not in _API:
        raise AttributeError(f"module 'selective_jax' has no attribute {name!r}")
    return getattr(importlib.import_module(f"selective_jax.{_API[name]}"), name)


def __dir__():
    return __all__
