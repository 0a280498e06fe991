"""The ``view`` subcommand, offered to the core CLI through the entry-point group
``carpal_denoise.commands`` (so the core never imports the GUI).

Importing this module loads no Qt: the viewer is imported when the command runs, and a
missing ``gui`` extra is a one-line error.
"""

from __future__ import annotations

from carpal_denoise.cli.main import Command, UsageError

__all__ = ["VIEW"]

_GUI_MODULES = ("PySide6", "pyvista", "pyvistaqt", "superqt")


def _view(argv: list[str]) -> int:
    import importlib.util

    missing = [m for m in _GUI_MODULES if importlib.util.find_spec(m) is None]
    if missing:
        raise UsageError(
            f"the viewer needs {', '.join(missing)}: pip install 'carpal-denoise[gui]'"
        )
    from carpal_denoise.app.__main__ import main

    return int(main(argv) or 0)


VIEW = Command(
    name="view",
    help="open the comparison viewer (see `carpal-denoise view --help`)",
    main=_view,
)
