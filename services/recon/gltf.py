"""GLB export of meshes for game engines (Unreal, Unity, Godot, Blender), geo-referenced.

glTF 2.0 is right-handed with +Y up (spec §3.4); the world frame is ENU (+Z up). Vertices are
written as (x_gltf, y_gltf, z_gltf) = (east, up, −north), a proper rotation, so triangles keep their
counter-clockwise-from-outside winding. The geographic zero and the frame travel in ``extras`` of
the asset, the scene and the node, where importers keep custom properties (Blender: "Custom
Properties"; Godot: ``GLTFDocument`` extras; Unreal/Unity glTF importers: metadata).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ENU_TO_GLTF = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""glTF = ENU_TO_GLTF @ enu: east → +X, up → +Y, north → −Z."""


def glb_bytes(vertices: np.ndarray, triangles: np.ndarray, normals: np.ndarray | None = None,
              geo_zero: tuple | None = None, name: str = "tile", extras: dict | None = None) -> bytes:
    """One mesh as a binary glTF (GLB) blob."""
    import pygltflib as g

    v = (np.asarray(vertices, dtype=np.float64) @ ENU_TO_GLTF.T).astype(np.float32)
    t = np.ascontiguousarray(np.asarray(triangles, dtype=np.uint32).reshape(-1, 3))
    blobs, views, accessors = [], [], []
    offset = 0

    def add(arr: np.ndarray, target: int, acc: dict) -> int:
        nonlocal offset
        data = np.ascontiguousarray(arr).tobytes()
        pad = (-len(data)) % 4
        views.append(g.BufferView(buffer=0, byteOffset=offset, byteLength=len(data), target=target))
        blobs.append(data + b"\0" * pad)
        offset += len(data) + pad
        accessors.append(g.Accessor(bufferView=len(views) - 1, **acc))
        return len(accessors) - 1

    idx = add(t.ravel(), g.ELEMENT_ARRAY_BUFFER, dict(componentType=g.UNSIGNED_INT, count=int(t.size), type=g.SCALAR))
    pos = add(v, g.ARRAY_BUFFER, dict(componentType=g.FLOAT, count=len(v), type=g.VEC3,
                                      min=v.min(axis=0).tolist() if len(v) else [0, 0, 0],
                                      max=v.max(axis=0).tolist() if len(v) else [0, 0, 0]))
    attrs = g.Attributes(POSITION=pos)
    if normals is not None and len(normals) == len(vertices):
        nn = (np.asarray(normals, dtype=np.float64) @ ENU_TO_GLTF.T).astype(np.float32)
        attrs.NORMAL = add(nn, g.ARRAY_BUFFER, dict(componentType=g.FLOAT, count=len(nn), type=g.VEC3))
    meta = {"frame": "local ENU around geo_zero; glTF axes X=east, Y=up, Z=-north", "units": "m",
            **({"geo_zero": {"lat_deg": float(geo_zero[0]), "lon_deg": float(geo_zero[1]), "h_m": float(geo_zero[2])}}
               if geo_zero is not None else {}), **(extras or {})}
    gl = g.GLTF2(
        asset=g.Asset(version="2.0", generator="aerotwin recon", extras=meta),
        scene=0, scenes=[g.Scene(nodes=[0], extras=meta)], nodes=[g.Node(mesh=0, name=name, extras=meta)],
        meshes=[g.Mesh(name=name, primitives=[g.Primitive(attributes=attrs, indices=idx, mode=g.TRIANGLES)])],
        accessors=accessors, bufferViews=views, buffers=[g.Buffer(byteLength=offset)])
    gl.set_binary_blob(b"".join(blobs))
    return b"".join(gl.save_to_bytes())


def write_glb(path: str | Path, vertices: np.ndarray, triangles: np.ndarray, normals: np.ndarray | None = None,
              geo_zero: tuple | None = None, name: str = "tile", extras: dict | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(glb_bytes(vertices, triangles, normals, geo_zero, name, extras))
    tmp.replace(path)  # a game engine watching the folder never sees half a file
    return path


def read_glb(path: str | Path) -> tuple[np.ndarray, np.ndarray, dict]:
    """(vertices ENU (V,3), triangles (T,3), asset extras) of a GLB this module wrote."""
    import pygltflib as g

    gl = g.GLTF2().load(str(path))
    blob = gl.binary_blob()
    prim = gl.meshes[0].primitives[0]

    def arr(i: int, dtype, width: int) -> np.ndarray:
        acc = gl.accessors[i]
        bv = gl.bufferViews[acc.bufferView]
        return np.frombuffer(blob, dtype=dtype, count=acc.count * width,
                             offset=bv.byteOffset + (acc.byteOffset or 0)).reshape(-1, width)

    v = arr(prim.attributes.POSITION, np.float32, 3).astype(np.float64) @ ENU_TO_GLTF  # inverse = transpose
    t = arr(prim.indices, np.uint32, 1).reshape(-1, 3).astype(np.int64)
    return v, t, dict(gl.asset.extras or {})
