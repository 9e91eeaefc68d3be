"""A low-poly Panda for fast TinyRenderer images: collision meshes as visuals, in stock colours.

The design in full: docs/design/mvd.envs.panda_lowpoly.md.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)

LOWPOLY_VERSION = 1
"""Bump when the generated meshes change, so that stale caches are rebuilt."""
_STOCK_VISUALS = ("link1", "link2", "link3", "link4", "link5", "link6", "hand", "finger")
"""Links whose stock visual is a dense mesh (link0 and link7 already use collision meshes)."""
_SPLIT_STD = 30.0
"""A triangle whose sample colours spread more than this (0-255 scale) is split in four once."""
_QUANT = 8
"""Palette colours are rounded to multiples of this."""
# Barycentric sample points per triangle: the centroid and points towards each corner and edge.
_SAMPLES = np.array(
    [[1, 1, 1], [4, 1, 1], [1, 4, 1], [1, 1, 4], [2, 2, 1], [2, 1, 2], [1, 2, 2]], float
)
_SAMPLES /= _SAMPLES.sum(1, keepdims=True)


def cache_root() -> Path:
    env = os.environ.get("MVD_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "mvd-cluster"


def lowpoly_urdf() -> str:
    """Path of the low-poly Panda URDF, built on first use."""
    import pybullet_data

    src = Path(pybullet_data.getDataPath()) / "franka_panda"
    urdf_text = (src / "panda.urdf").read_text()
    key = hashlib.sha1(f"{LOWPOLY_VERSION}:{_SPLIT_STD}:{_QUANT}:{urdf_text}".encode()).hexdigest()
    root = cache_root()
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError:
        root = Path(tempfile.gettempdir()) / "mvd-cluster"
        root.mkdir(parents=True, exist_ok=True)
    final = root / f"panda-lowpoly-{key[:12]}"
    if not (final / "panda.urdf").exists():
        tmp = Path(tempfile.mkdtemp(dir=root, prefix=".panda-lowpoly-"))
        _build(src, tmp)
        try:
            tmp.rename(final)
            log.info("built the low-poly Panda meshes in %s", final)
        except OSError:  # another process won the race: use its copy
            shutil.rmtree(tmp, ignore_errors=True)
    return str(final / "panda.urdf")


def _build(src: Path, out: Path) -> None:
    from PIL import Image
    from scipy.spatial import cKDTree

    shutil.copytree(src / "meshes" / "collision", out / "meshes" / "collision")
    texture = np.asarray(Image.open(src / "meshes" / "visual" / "colors.png").convert("RGB"))
    tris: dict[str, NDArray[np.float64]] = {}
    colours: dict[str, NDArray[np.float64]] = {}
    for name in _STOCK_VISUALS:
        v, vt, f = _read_obj(src / "meshes" / "visual" / f"{name}.obj")
        stock_colour = _texture_at(texture, vt[f[:, 3:]].mean(1))
        tree = cKDTree(v[f[:, :3]].mean(1))
        cv, _, cf = _read_obj(src / "meshes" / "collision" / f"{name}.obj")
        t = cv[cf[:, :3]]  # (T, corner, xyz)
        keep_t, keep_c = [], []
        for last in (False, True):
            points = np.einsum("sk,tkd->tsd", _SAMPLES, t)
            _, nearest = tree.query(points.reshape(-1, 3))
            c = stock_colour[nearest].reshape(len(t), len(_SAMPLES), 3)
            split = np.zeros(len(t), bool) if last else c.std(1).max(1) > _SPLIT_STD
            keep_t.append(t[~split])
            keep_c.append(c[~split].mean(1))
            t = _subdivide(t[split])
        tris[name], colours[name] = np.concatenate(keep_t), np.concatenate(keep_c)
    every = np.concatenate(list(colours.values()))
    palette, index = np.unique(np.round(every / _QUANT).astype(int), axis=0, return_inverse=True)
    side = int(np.ceil(np.sqrt(len(palette))))
    cell = 4  # texels per palette entry, so that sampling at the cell centre is exact
    img = np.zeros((side * cell, side * cell, 3), np.uint8)
    for i, rgb in enumerate(np.clip(palette * _QUANT, 0, 255)):
        r, c = divmod(i, side)
        img[r * cell : (r + 1) * cell, c * cell : (c + 1) * cell] = rgb
    low = out / "meshes" / "lowpoly"
    low.mkdir(parents=True)
    Image.fromarray(img).save(low / "palette.png")
    mtl = ["newmtl stock", "Ka 1 1 1", "Kd 1 1 1", "Ks 0.1 0.1 0.1", "Ns 10", "d 1", "illum 2"]
    (low / "lowpoly.mtl").write_text("\n".join([*mtl, "map_Kd palette.png"]) + "\n")
    start = 0
    for name in _STOCK_VISUALS:
        t = tris[name]
        idx = index[start : start + len(t)]
        start += len(t)
        uv = np.stack([(idx % side + 0.5) / side, 1.0 - (idx // side + 0.5) / side], 1)
        normal = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
        lines = ["mtllib lowpoly.mtl", "usemtl stock"]
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in t.reshape(-1, 3)]
        lines += [f"vt {u:.6f} {w:.6f}" for u, w in uv]
        lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in normal]
        # One texture coordinate and one normal per triangle: flat colour, flat shading.
        lines += [
            f"f {3 * k + 1}/{k + 1}/{k + 1} {3 * k + 2}/{k + 1}/{k + 1} {3 * k + 3}/{k + 1}/{k + 1}"
            for k in range(len(t))
        ]
        (low / f"{name}.obj").write_text("\n".join(lines) + "\n")
    urdf = (src / "panda.urdf").read_text().replace("meshes/visual/", "meshes/lowpoly/")
    (out / "panda.urdf").write_text(urdf)


def _read_obj(path: Path) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Vertices, texture coordinates and triangles (v0, v1, v2, vt0, vt1, vt2; -1: no vt)."""
    v: list[list[float]] = []
    vt: list[list[float]] = []
    faces: list[tuple[int, ...]] = []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            v.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("vt "):
            vt.append([float(x) for x in line.split()[1:3]])
        elif line.startswith("f "):
            corners = [w.split("/") for w in line.split()[1:]]
            vi = [int(c[0]) - 1 for c in corners]
            ti = [int(c[1]) - 1 if len(c) > 1 and c[1] else -1 for c in corners]
            for k in range(1, len(vi) - 1):  # fan-triangulate polygons
                faces.append((vi[0], vi[k], vi[k + 1], ti[0], ti[k], ti[k + 1]))
    return np.array(v), np.array(vt).reshape(-1, 2), np.array(faces, dtype=np.int64)


def _texture_at(texture: NDArray[np.uint8], uv: NDArray[np.float64]) -> NDArray[np.float64]:
    h, w = texture.shape[:2]
    rows = np.clip(((1.0 - uv[:, 1]) * (h - 1)).astype(int), 0, h - 1)
    cols = np.clip((uv[:, 0] * (w - 1)).astype(int), 0, w - 1)
    return texture[rows, cols].astype(np.float64)


def _subdivide(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """Split each triangle into four at its edge midpoints (same winding)."""
    a, b, c = t[:, 0], t[:, 1], t[:, 2]
    ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
    return np.concatenate(
        [np.stack(x, 1) for x in ([a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca])]
    )
