"""carpal-denoise desktop viewer (PySide6 + pyvistaqt)."""
