"""Transitional alias of ``anfc_jax.files`` (this name shadowed the standard library's ``io``).

Import ``anfc_jax.files``; this alias stays until ``tuning/`` no longer imports ``anfc_jax.io``.
"""
from .files import *  # noqa: F401,F403
from .files import __all__  # noqa: F401
