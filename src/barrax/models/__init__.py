"""Learned dynamics models: the CRABS probabilistic ensemble."""

from .ensemble import PRESETS, Ensemble, EnsembleConfig, Normalizer, fit, init, init_optimizer

__all__ = ["PRESETS", "Ensemble", "EnsembleConfig", "Normalizer", "fit", "init", "init_optimizer"]
