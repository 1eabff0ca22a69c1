"""Geometry built with trimesh: the egg of FragileGrasp and the taxel layout on a finger pad."""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from moss_core.io import atomic_path

CACHE = Path(os.environ.get("MOSS_SIM_CACHE", Path(tempfile.gettempdir()) / "moss_sim_meshes"))


def egg_mesh(radius: float = 0.024, height_ratio: float = 1.3, taper: float = 0.18) -> trimesh.Trimesh:
    """An egg: a unit icosphere scaled to an ellipsoid whose top half is longer and narrower.

    radius is the equatorial half-width (m); the long axis is z (height = 2 * radius * height_ratio).
    The taper shrinks the horizontal radius linearly with z so the top end is pointier.
    """
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    v = sphere.vertices.copy()
    z = v[:, 2]
    v[:, :2] *= (1.0 - taper * z)[:, None]  # narrower above the equator
    v *= np.array([radius, radius, radius * height_ratio])
    egg = trimesh.Trimesh(vertices=v, faces=sphere.faces, process=True)
    egg.apply_translation(-egg.bounds.mean(axis=0) * np.array([1.0, 1.0, 0.0]))
    return egg


def export_stl(mesh: trimesh.Trimesh, stem: str) -> Path:
    """Write the mesh once per content into the cache folder and return its path."""
    digest = hashlib.sha1(mesh.vertices.tobytes() + mesh.faces.tobytes()).hexdigest()[:10]
    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"{stem}_{digest}.stl"
    if not path.exists():
        with atomic_path(path) as tmp:
            mesh.export(tmp, file_type="stl")
    return path


def taxel_layout(half_size: np.ndarray, inward_axis: int, inward_sign: float, units: int = 5) -> np.ndarray:
    """Unit positions on a pad's contact face, in the pad geom frame: [units, 3].

    The pad is a box with ``half_size``; its contact face is the one whose outward normal is
    ``inward_sign * e_{inward_axis}`` (it faces the other finger).  Units sit on a cross
    (centre + 4 arms at 60 % of the face's half extents), like an AnySkin patch, and are projected
    onto the mesh surface with trimesh's closest-point query.
    """
    box = trimesh.creation.box(extents=2.0 * np.asarray(half_size, dtype=float))
    face_axes = [a for a in range(3) if a != inward_axis]
    pattern = [(0.0, 0.0), (0.6, 0.0), (-0.6, 0.0), (0.0, 0.6), (0.0, -0.6)][:units]
    points = np.zeros((len(pattern), 3))
    for i, (u, w) in enumerate(pattern):
        points[i, face_axes[0]] = u * half_size[face_axes[0]]
        points[i, face_axes[1]] = w * half_size[face_axes[1]]
        points[i, inward_axis] = inward_sign * 2.0 * half_size[inward_axis]  # outside, then project
    on_surface, _, _ = trimesh.proximity.closest_point(box, points)
    return np.asarray(on_surface, dtype=np.float64)
