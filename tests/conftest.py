"""Shared fixtures: small procedural meshes and the optional real-data folder."""

from __future__ import annotations

import fcntl
import os
import struct
import subprocess
import sys
import termios
from pathlib import Path

import numpy as np
import pytest

from carpal_denoise.mesh.topology import Topology

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


def shared_mesh(relpath: str) -> Path:
    """Path of a mesh in ../shared/data; skips the test when it is absent."""
    path = SHARED_DATA / relpath
    if not path.is_file():
        pytest.skip(f"shared data not available: {relpath}")
    return path


def icosphere(subdivisions: int = 3, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere by midpoint subdivision: closed, manifold, near-equilateral."""
    t = (1.0 + 5**0.5) / 2.0
    V = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    F = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], np.int64)
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    for _ in range(subdivisions):
        topo = Topology(F, len(V))
        mid = V[topo.edges].mean(axis=1)
        V = np.concatenate([V, mid / np.linalg.norm(mid, axis=1, keepdims=True)])
        ab, bc, ca = (topo.face_edges + topo.n_vertices).T
        a, b, c = F.T
        F = np.concatenate(
            [np.stack(t, 1) for t in ((a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca))]
        )
    return V * radius, F


def grid_plane(n: int = 12, size: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Flat square z = 0 with n x n vertices (open boundary)."""
    x, y = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n), indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int64)
    return V, F


def cube(n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Closed axis-aligned cube [-1, 1]^3, each side an n x n grid, shared edges welded."""
    faces, verts = [], []
    P, Fp = grid_plane(n, 2.0)
    P = P - [1.0, 1.0, 0.0]
    frames = [
        (np.eye(3), 1.0), (np.eye(3)[[1, 0, 2]], -1.0),
        (np.eye(3)[[1, 2, 0]], 1.0), (np.eye(3)[[2, 1, 0]], -1.0),
        (np.eye(3)[[2, 0, 1]], 1.0), (np.eye(3)[[0, 2, 1]], -1.0),
    ]
    for k, (R, sgn) in enumerate(frames):
        Q = P.copy()
        Q[:, 2] = sgn
        Q = Q @ R
        faces.append(Fp + k * len(P))
        verts.append(Q)
    V = np.concatenate(verts)
    F = np.concatenate(faces)
    key = np.round(V, 9)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    V = V[first[order]]
    F = rank[inverse.reshape(-1)][F]
    # orient every face outward
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    flip = np.einsum("ij,ij->i", n, V[F].mean(axis=1)) < 0
    F[flip] = F[flip][:, [0, 2, 1]]
    return V, F.astype(np.int64)


@pytest.fixture
def sphere():
    return icosphere(3)


@pytest.fixture
def box():
    return cube(8)


@pytest.fixture
def plane():
    return grid_plane(12)


def run_cli_on_pty(*args, cols: int = 120, timeout: float = 60):
    """Run ``carpal-denoise ARGS`` with stderr on a pseudo-terminal of ``cols`` columns and
    stdout on a pipe; return ``(returncode, stdout, terminal text)``."""
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, cols, 0, 0))
    proc = subprocess.Popen([sys.executable, "-m", "carpal_denoise", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=slave, stdin=subprocess.DEVNULL)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:  # EIO: the child closed its end
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    out = proc.stdout.read().decode()
    proc.wait(timeout)
    return proc.returncode, out, b"".join(chunks).decode(errors="replace")


def scan_like(kind: str, n: int = 110, seed: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """A depth map z(x, y) triangulated on a jittered grid that is denser on one side
    (open boundary, non-uniform triangles), as a range scan gives: ``'smooth'`` is a sum of
    broad bumps, ``'roof'`` two planes meeting at a crease plus a gentle bump."""
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    u = u + rng.uniform(-0.3, 0.3, u.shape) / n
    v = v + rng.uniform(-0.3, 0.3, v.shape) / n
    x, y = np.clip(u.ravel(), 0, 1) ** 1.6, np.clip(v.ravel(), 0, 1)  # denser near x = 0
    if kind == "smooth":
        z = (0.25 * np.exp(-((x - 0.3) ** 2 + (y - 0.4) ** 2) / 0.05)
             + 0.15 * np.exp(-((x - 0.7) ** 2 + (y - 0.7) ** 2) / 0.03) + 0.1 * np.sin(3 * y))
    else:
        z = 0.35 - 0.7 * np.abs(x - 0.5) + 0.05 * np.exp(-((y - 0.5) ** 2) / 0.1)
    P = np.stack([x, y], axis=1)
    F = Delaunay(P).simplices.astype(np.int64)
    a, b, c = P[F[:, 0]], P[F[:, 1]], P[F[:, 2]]
    area = 0.5 * np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    F = F[area > 1e-12]  # drop slivers of the hull
    return np.stack([x, y, z], axis=1), F
