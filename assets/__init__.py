"""Meshes the project generates itself (``make_assets.py``), shipped as package data of
``carpal_denoise.assets`` and read with :mod:`importlib.resources`."""
