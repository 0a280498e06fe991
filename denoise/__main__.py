"""``python -m carpal_denoise``: the ``carpal-denoise`` command."""

import sys

from carpal_denoise.cli import main

sys.exit(main())
