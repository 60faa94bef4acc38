"""The ``anfc`` command line (thin: parse, validate into frozen config, call the library, write)."""
from .main import main

__all__ = ["main"]
