"""The ``carpal-denoise`` command line (:mod:`.main`)."""

from carpal_denoise.cli.main import main

__all__ = ["main"]
