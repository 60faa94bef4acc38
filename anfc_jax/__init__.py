"""anfc-jax: differentiable simulation of adaptive neural funnel control for two-inertia servos.

Layers (imports go downwards only): ``sim`` (the simulator) ← ``config`` (presets, schema)
← ``experiments`` (batches, compare, sweep) ← ``cli``; the ``tuning`` package sits on top
of all of them and ``anfc_jax`` never imports it.
"""
__version__ = "0.1.0"

# ANFC_FAST_COMPILE=1 (opt-in; the test suite sets it): XLA:CPU compiles with its older (non-MLIR)
# fusion emitters. Measured on the 2-core CPU, jaxlib 0.10.2, float64: an ANFC rollout compiles in
# 0.60 s instead of 1.35 s, a PID rollout in 0.48 s instead of 1.27 s, a tuning gradient in 9.8 s
# instead of 11.0 s (beside other work), at the same run time for one run (42 vs 43 ms for 3 s); but a vectorised batch
# runs 1.3-1.5x slower (ANFC, B = 4096, 1 s: float64 2.18 vs 1.64 s, float32 1.46 vs 0.99 s), so it
# is not the default.
# Results move by an ulp against the default emitters (fusion differs); every process that sees
# the variable (CLIs, workers, subprocesses) sets the same flag, so bitwise claims hold among them.
# Applied only if XLA_FLAGS does not choose the emitters already, only for the jaxlib versions it
# was measured on (an unknown flag aborts XLA at start-up), and only before JAX's backends start.
_FAST_COMPILE_FLAG = "--xla_cpu_use_fusion_emitters=false"
_MEASURED_JAXLIB = ((0, 10), (0, 11))  # [from, to) of jaxlib (major, minor)


def _set_compile_flags() -> None:
    import os
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("ANFC_FAST_COMPILE", "0") != "1" or "xla_cpu_use_fusion_emitters" in flags:
        return
    try:
        from importlib.metadata import version
        major_minor = tuple(int(v) for v in version("jaxlib").split(".")[:2])
    except Exception:  # noqa: BLE001 - no jaxlib metadata: leave the flags alone
        return
    if _MEASURED_JAXLIB[0] <= major_minor < _MEASURED_JAXLIB[1]:
        os.environ["XLA_FLAGS"] = (flags + " " + _FAST_COMPILE_FLAG).strip()


_set_compile_flags()
