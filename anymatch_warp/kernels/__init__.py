"""Warp kernels and their launch functions: no models, no files, no randomness.

Another Warp project can import the ``@wp.func`` building blocks and launch the kernels in its
own graphs; every kernel has exactly one host function here that checks shapes and launches it.
"""
