"""Evaluation: noise models (:mod:`.noise`), metrics (:mod:`.metrics`) and the pipeline
that runs a method on a case and measures it (:mod:`.pipeline`)."""

from carpal_denoise.evaluation.metrics import Metrics, compute_metrics
from carpal_denoise.evaluation.noise import NOISE_MODELS, add_noise

__all__ = ["Metrics", "NOISE_MODELS", "add_noise", "compute_metrics"]
