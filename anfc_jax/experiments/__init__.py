"""Applications on top of the simulator: reference families, plant draws, chunked/sharded batch
evaluation and storage, ``compare``, ``sweep`` and their figures."""
