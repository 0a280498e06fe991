"""Generate the meshes shipped in ``assets/`` (run from anywhere; writes beside this file).

``frog_bone.ply``
    One bone of the frog CT label volume that ships inside the pyvista wheel
    (``pyvista/examples/frog_tissues.vti``, label 13 = skeleton): the fifth-largest
    face-connected skeleton component, holes filled, blurred with a 1-voxel Gaussian,
    resampled at half the voxel size (linear) and contoured at 0.5 (marching cubes,
    about 61k vertices), largest surface component kept, then reduced to 15k vertices by
    quadric decimation with volume preservation.  Decimation replaces the slivers of
    marching cubes by near-regular triangles (mean circumradius/shortest edge 3.4 -> 0.98).
    Closed, manifold, genus 3, about 15k vertices (the size class of the paper's carpal
    bones).
    Units: voxel units (x, y spacing 1, z spacing 1.5).
``sharp_block.ply``
    A procedural model with sharp features: a uniformly triangulated box whose top and
    bottom are folded into a roof by ``z += 0.5 * |x|`` (a crease along x = 0 besides
    the box's own edges).  Closed, manifold, about 6k vertices.

Both faces are oriented outward (positive signed volume).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from carpal_denoise.evaluation.metrics import signed_volume  # noqa: E402
from carpal_denoise.mesh.io import write_mesh  # noqa: E402
from carpal_denoise.mesh.validate import mesh_report  # noqa: E402


def _outward(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    return F if signed_volume(V, F) > 0 else F[:, ::-1].copy()


def frog_bone() -> tuple[np.ndarray, np.ndarray]:
    import pyvista as pv
    import scipy.ndimage as ndi
    from pyvista import examples

    grid = pv.read(Path(examples.__file__).parent / "frog_tissues.vti")
    labels = np.asarray(grid.point_data["MetaImage"]).reshape(grid.dimensions[::-1])  # z, y, x
    skeleton = labels == 13
    comp, _ = ndi.label(skeleton)
    sizes = np.bincount(comp.ravel())
    sizes[0] = 0
    pick = int(np.argsort(sizes)[::-1][4])
    bone = comp == pick
    idx = np.argwhere(bone)
    lo, hi = idx.min(axis=0) - 3, idx.max(axis=0) + 4
    crop = ndi.binary_fill_holes(bone[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]).astype(float)
    crop = ndi.gaussian_filter(crop, 1.0)
    crop = ndi.zoom(crop, 2, order=1)
    sx, sy, sz = grid.spacing
    img = pv.ImageData(dimensions=crop.shape[::-1], spacing=(sx / 2, sy / 2, sz / 2),
                       origin=(lo[2] * sx, lo[1] * sy, lo[0] * sz))
    img.point_data["m"] = crop.ravel()
    surf = img.contour([0.5], scalars="m").triangulate().clean()
    surf = surf.connectivity("largest").clean()
    surf = surf.decimate(1.0 - 15000 / surf.n_points, volume_preservation=True).clean()
    V = np.asarray(surf.points, dtype=np.float64)
    F = np.asarray(surf.regular_faces, dtype=np.int64)
    return V, _outward(V, F)


def sharp_block(level: int = 31) -> tuple[np.ndarray, np.ndarray]:
    import pyvista as pv

    box = pv.Box(bounds=(-1.0, 1.0, -0.6, 0.6, -0.5, 0.5), level=level, quads=False).clean()
    V = np.asarray(box.points, dtype=np.float64).copy()
    V[:, 2] += 0.5 * np.abs(V[:, 0])
    F = np.asarray(box.regular_faces, dtype=np.int64)
    return V, _outward(V, F)


def main() -> None:
    for name, make in (("frog_bone.ply", frog_bone), ("sharp_block.ply", sharp_block)):
        V, F = make()
        rep = mesh_report(V, F)
        if not (rep.closed and rep.components == 1 and rep.degenerate_faces == 0):
            raise SystemExit(f"{name}: generated mesh is not clean: {rep}")
        write_mesh(HERE / name, V, F)
        print(f"{name}: {rep.vertices} vertices, {rep.faces} faces, "
              f"mean edge {rep.mean_edge_length:.4g}")


if __name__ == "__main__":
    main()
