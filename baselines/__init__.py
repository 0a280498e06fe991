"""Comparison methods.  Each public module registers its methods with
:func:`denoise.registry.register`; the registry imports every module here on first use.

Module level imports are numpy and scipy only; open3d is imported inside the functions
that call it.
"""
