"""Experiments: :mod:`.bench` (Tables 1-2), :mod:`.tune` (parameter search),
:mod:`.session` (saved runs) and :mod:`.figures` (the paper's figures; needs matplotlib
and pyvista, imported only when a figure is made)."""
