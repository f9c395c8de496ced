"""Training: one resumable trainer, the diffusion and corrector recipes, the data they read,
and the folds of the cross-validation."""
