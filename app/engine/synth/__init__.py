"""Synthetic data with known truth: ``panel`` (fuel-model panels) and ``traffic`` (car-following traces)."""
