"""Learning: training the policies (torch), loading them for inference and the Σ update (numpy).

Names are imported on first use, so ``import dipa_cli.learning`` or using only inference and
the Σ estimate never imports torch.
"""

from importlib import import_module

_EXPORTS = {
    "TrainConfig": "train",
    "TrainResult": "train",
    "NetworkFit": "train",
    "train_system": "train",
    "train_systems": "train",
    "TrainJob": "train",
    "LearnedSystem": "system",
    "SigmaEstimate": "disturbance",
    "estimate_sigma": "disturbance",
    "predicted_modes_on_data": "disturbance",
    "update_disturbance": "disturbance",
    "crossfit_sigma": "crossfit",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(f"{__name__}.{_EXPORTS[name]}"), name)
