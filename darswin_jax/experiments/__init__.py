"""Diagnostic and ablation experiments, each a `python -m darswin_jax.experiments.NAME` command."""
