"""Comparison methods.  Each module defines :class:`carpal_denoise.Method` objects that
the entry-point group ``carpal_denoise.methods`` in ``pyproject.toml`` names.

Module level imports are numpy and scipy only; open3d is imported inside the functions
that call it.
"""
