"""anfc-jax: differentiable simulation of adaptive neural funnel control for two-inertia servos.

Layers (imports go downwards only): ``sim`` (the simulator) ← ``config`` (presets, schema)
← ``experiments`` (batches, compare, sweep) ← ``cli``; the ``tuning`` package sits on top
of all of them and ``anfc_jax`` never imports it.
"""
__version__ = "0.1.0"
