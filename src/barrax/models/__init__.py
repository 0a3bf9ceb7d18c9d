"""Learned dynamics models: the CRABS probabilistic ensemble and the soft-barrier neural SDE."""

from . import ensemble, neural_sde
from .ensemble import PRESETS, Ensemble, EnsembleConfig, Normalizer, fit, init, init_optimizer

__all__ = ["PRESETS", "ensemble", "neural_sde", "Ensemble", "EnsembleConfig", "Normalizer", "fit", "init", "init_optimizer"]
