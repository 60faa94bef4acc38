"""The simulator: plant, CTD, funnel, ESN, controllers, references, the closed-loop rollout, metrics.

Pure JAX; imports nothing from the rest of ``anfc_jax`` (config, experiments, cli sit on top).
"""
