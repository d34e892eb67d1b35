"""Binary glTF 2.0 (GLB) of one mesh or one point set, valid for the Khronos validator, geo-referenced.

Frames. Vertices come in a *scene frame*: metres, axes east, north, up (the map's local ENU around its
geographic zero, or a projected CRS's easting, northing, height around a recorded offset). glTF is
right-handed with +Y up (spec §3.4), so every vector is written as (x, y, z)_glTF = (east, up, −north),
a proper rotation (``ENU_TO_GLTF``), and triangles keep their counter-clockwise-from-outside winding.

Precision. float32 has a 24-bit mantissa: a coordinate of 674,524 m is stored to 6 cm. So positions are
written relative to a local origin (default: the centre of their bounding box) and that origin is the
node's ``translation`` (JSON, a double): ``scene position = node.translation + POSITION``, exact to
float32 of the local offsets — a tile of a few hundred metres keeps ~10 µm.

Validity (what the validator checks and this module guarantees): POSITION with exact float32 min/max;
triangles that repeat a vertex or have zero area are dropped and so are vertices no triangle uses;
NORMAL is unit length (given normals normalised; where a given normal is zero or not finite, the
area-weighted normal of the vertex's triangles; where even that vanishes the attribute is omitted
rather than invented); one material (non-metallic grey, since glTF's default material is fully metallic
and renders black without an environment map).

Extras (``asset.extras``, repeated on the scene and the node, where importers keep custom properties:
Blender "Custom Properties", Godot ``GLTFDocument`` extras, Unreal/Unity importers' metadata):

- ``frame``: one sentence naming the scene frame and the axis mapping;
- ``units``: ``"m"``;
- ``origin_enu``: the node translation in the scene frame (east, north, up), metres;
- ``geo_zero``: ``{lat_deg, lon_deg, h_m}`` (WGS84) of the scene frame's origin, where known;
- anything the caller adds (recon: ``tile``, ``version``, ``bounds``; file mode: ``crs``, ``offset``,
  ``unit_m`` — see ``aerotwin.recon.fileio``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ENU_TO_GLTF = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""glTF = ENU_TO_GLTF @ enu: east → +X, up → +Y, north → −Z."""

FRAME = "scene frame: east, north, up in metres around origin_enu; glTF axes X=east, Y=up, Z=-north"
BASE_COLOR = (0.8, 0.8, 0.78, 1.0)
"""Light grey, non-metallic, fully rough: a surface without texture that every renderer lights alike."""


class DegenerateMesh(ValueError):
    """Nothing valid to write: no finite vertex, or no triangle with an area."""


def clean_triangles(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(used vertex indices, remapped triangles, kept triangle mask): triangles that repeat a vertex,
    touch a non-finite vertex or have zero area (|cross| = 0 in float64) are dropped, then vertices no
    triangle uses. Raises DegenerateMesh when no triangle is left."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if len(t) and (t.min() < 0 or t.max() >= len(v)):
        raise DegenerateMesh(f"triangle indices outside 0..{len(v) - 1}")
    finite = np.isfinite(v).all(axis=1)
    keep = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2]) & finite[t].all(axis=1)
    if keep.any():
        tri = v[t[keep]]
        area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        keep[np.flatnonzero(keep)[area2 <= 0.0]] = False
    if not keep.any():
        raise DegenerateMesh(f"no triangle with an area among {len(t)}")
    used = np.zeros(len(v), bool)
    used[t[keep].ravel()] = True
    remap = np.cumsum(used) - 1
    return np.flatnonzero(used), remap[t[keep]], keep


def unit_normals(vertices: np.ndarray, triangles: np.ndarray, normals: np.ndarray | None) -> np.ndarray | None:
    """Unit vertex normals (V,3) float64, or None where some vertex has no defined normal.

    A given normal is normalised; a zero or non-finite one is replaced by the area-weighted sum of the
    vertex's triangle normals (the cross products), normalised; if that sum is zero too, None."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    n = np.full(v.shape, np.nan) if normals is None else np.array(normals, dtype=np.float64).reshape(v.shape)
    length = np.linalg.norm(n, axis=1)
    bad = ~np.isfinite(length) | (length < 1e-12)
    if bad.any():
        tri = v[t]
        face = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2·area: area weighting
        acc = np.zeros_like(v)
        for k in range(3):
            np.add.at(acc, t[:, k], face)
        n[bad] = acc[bad]
        length = np.linalg.norm(n, axis=1)
        if (~np.isfinite(length) | (length < 1e-12)).any():
            return None
    return n / length[:, None]


def glb_bytes(vertices: np.ndarray, triangles: np.ndarray | None = None, normals: np.ndarray | None = None,
              geo_zero: tuple | None = None, name: str = "tile", extras: dict | None = None,
              colors: np.ndarray | None = None, origin: np.ndarray | None = None) -> bytes:
    """One mesh (``triangles`` given) or one point set (``triangles=None``: a POINTS primitive) as GLB.

    ``vertices`` (V,3) in the scene frame (east, north, up; m); ``normals`` (V,3) optional; ``colors``
    (V,3) uint8 RGB optional (COLOR_0); ``origin`` the node translation in the scene frame (default
    the bounding box's centre). Raises DegenerateMesh when nothing valid is left to write."""
    import pygltflib as g

    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    col = None if colors is None else np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    nrm = None if normals is None or len(normals) != len(v) else np.asarray(normals, np.float64).reshape(-1, 3)
    if triangles is not None:
        used, t, _ = clean_triangles(v, triangles)
        v = v[used]
        nrm = unit_normals(v, t, None if nrm is None else nrm[used])
        col = None if col is None else col[used]
    else:
        finite = np.isfinite(v).all(axis=1)
        if not finite.any():
            raise DegenerateMesh("no finite point")
        v, t = v[finite], None
        col = None if col is None else col[finite]
        if nrm is not None:
            length = np.linalg.norm(nrm[finite], axis=1, keepdims=True)
            nrm = nrm[finite] / length if (np.isfinite(length) & (length > 1e-12)).all() else None
    o = (0.5 * (v.min(axis=0) + v.max(axis=0))) if origin is None else np.asarray(origin, np.float64).reshape(3)
    p = ((v - o) @ ENU_TO_GLTF.T).astype(np.float32)

    blobs, views, accessors = [], [], []
    offset = 0

    def add(arr: np.ndarray, target: int | None, acc: dict, stride: int | None = None) -> int:
        nonlocal offset
        data = np.ascontiguousarray(arr).tobytes()
        views.append(g.BufferView(buffer=0, byteOffset=offset, byteLength=len(data), target=target,
                                  byteStride=stride))
        blobs.append(data + b"\0" * ((-len(data)) % 4))
        offset += len(blobs[-1])
        accessors.append(g.Accessor(bufferView=len(views) - 1, **acc))
        return len(accessors) - 1

    attrs = g.Attributes(POSITION=add(p, g.ARRAY_BUFFER, dict(
        componentType=g.FLOAT, count=len(p), type=g.VEC3,
        min=[float(x) for x in p.min(axis=0)], max=[float(x) for x in p.max(axis=0)])))
    if nrm is not None:
        attrs.NORMAL = add((nrm @ ENU_TO_GLTF.T).astype(np.float32), g.ARRAY_BUFFER,
                           dict(componentType=g.FLOAT, count=len(nrm), type=g.VEC3))
    if col is not None:
        rgbx = np.zeros((len(col), 4), np.uint8)  # vertex attributes align to 4 bytes: RGB + one pad byte
        rgbx[:, :3] = col
        attrs.COLOR_0 = add(rgbx, g.ARRAY_BUFFER, dict(componentType=g.UNSIGNED_BYTE, normalized=True,
                                                       count=len(col), type=g.VEC3), stride=4)
    if t is not None:
        small = len(p) < 65536
        idx = add(t.ravel().astype(np.uint16 if small else np.uint32), g.ELEMENT_ARRAY_BUFFER,
                  dict(componentType=g.UNSIGNED_SHORT if small else g.UNSIGNED_INT, count=int(t.size), type=g.SCALAR))
        prim = g.Primitive(attributes=attrs, indices=idx, mode=g.TRIANGLES, material=0)
    else:
        prim = g.Primitive(attributes=attrs, mode=g.POINTS, material=0)
    meta = {"frame": FRAME, "units": "m", "origin_enu": [float(x) for x in o],
            **({"geo_zero": {"lat_deg": float(geo_zero[0]), "lon_deg": float(geo_zero[1]), "h_m": float(geo_zero[2])}}
               if geo_zero is not None else {}), **(extras or {})}
    gl = g.GLTF2(
        asset=g.Asset(version="2.0", generator="aerotwin", extras=meta),
        scene=0, scenes=[g.Scene(nodes=[0], extras=meta)],
        nodes=[g.Node(mesh=0, name=name, translation=[float(x) for x in ENU_TO_GLTF @ o], extras=meta)],
        meshes=[g.Mesh(name=name, primitives=[prim])],
        materials=[g.Material(name="surface", pbrMetallicRoughness=g.PbrMetallicRoughness(
            baseColorFactor=list(BASE_COLOR), metallicFactor=0.0, roughnessFactor=1.0))],
        accessors=accessors, bufferViews=views, buffers=[g.Buffer(byteLength=offset)])
    gl.set_binary_blob(b"".join(blobs))
    return b"".join(gl.save_to_bytes())


def write_atomic(path: str | Path, data: bytes) -> Path:
    """Write through a temporary file and rename: a watcher (a game engine, a tiles viewer) never sees
    half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)
    return path


def write_glb(path: str | Path, vertices: np.ndarray, triangles: np.ndarray | None = None,
              normals: np.ndarray | None = None, geo_zero: tuple | None = None, name: str = "tile",
              extras: dict | None = None, colors: np.ndarray | None = None,
              origin: np.ndarray | None = None) -> Path:
    return write_atomic(path, glb_bytes(vertices, triangles, normals, geo_zero, name, extras, colors, origin))


def read_glb(path: str | Path | bytes) -> tuple[np.ndarray, np.ndarray | None, dict]:
    """(vertices in the scene frame (V,3) float64 = node translation + POSITION, triangles (T,3) or None
    for points, asset extras) of a GLB this module wrote."""
    import pygltflib as g

    gl = g.GLTF2.load_from_bytes(path) if isinstance(path, (bytes, bytearray)) else g.GLTF2().load(str(path))
    blob = gl.binary_blob()
    prim = gl.meshes[0].primitives[0]
    dtypes = {g.FLOAT: np.float32, g.UNSIGNED_INT: np.uint32, g.UNSIGNED_SHORT: np.uint16}

    def arr(i: int, width: int) -> np.ndarray:
        acc = gl.accessors[i]
        bv = gl.bufferViews[acc.bufferView]
        return np.frombuffer(blob, dtype=dtypes[acc.componentType], count=acc.count * width,
                             offset=(bv.byteOffset or 0) + (acc.byteOffset or 0)).reshape(-1, width)

    shift = np.asarray(gl.nodes[0].translation or [0.0, 0.0, 0.0], dtype=np.float64)
    v = (arr(prim.attributes.POSITION, 3).astype(np.float64) + shift) @ ENU_TO_GLTF  # inverse = transpose
    t = None if prim.indices is None else arr(prim.indices, 1).reshape(-1, 3).astype(np.int64)
    return v, t, dict(gl.asset.extras or {})
