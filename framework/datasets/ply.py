"""PLY meshes as BOP stores them: mm, vertex normals, colours or a texture."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..types import Mesh

__all__ = ["read_mesh", "read_vertices", "write_ply"]


def write_ply(path: str | Path, mesh: Mesh, texture_name: str | None = None) -> None:
    """Write ``mesh`` as binary little-endian PLY (BOP's layout).

    Vertex properties: x y z, nx ny nz (when present), red green blue (when
    present), texture_u texture_v (when textured; the texture image is written
    next to the PLY as ``texture_name``, referenced by a ``TextureFile`` comment).
    """
    path = Path(path)
    v = mesh.vertices.astype("<f4")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    cols = [v]
    if mesh.vertex_normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        cols.append(mesh.vertex_normals.astype("<f4"))
    if mesh.vertex_colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        cols.append(mesh.vertex_colors)
    if mesh.uv is not None:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
        cols.append(mesh.uv.astype("<f4"))
    vert = np.empty(len(v), dtype=fields)
    names = [f[0] for f in fields]
    i = 0
    for block in cols:
        for j in range(block.shape[1]):
            vert[names[i]] = block[:, j]
            i += 1
    faces = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    faces["n"] = 3
    faces["idx"] = mesh.faces
    header = ["ply", "format binary_little_endian 1.0"]
    if mesh.texture is not None:
        texture_name = texture_name or path.with_suffix(".png").name
        header.append(f"comment TextureFile {texture_name}")
        import cv2

        cv2.imwrite(str(path.parent / texture_name), mesh.texture[:, :, ::-1])
    header.append(f"element vertex {len(v)}")
    ply_types = {"<f4": "float", "u1": "uchar"}
    header += [f"property {ply_types[t]} {n}" for n, t in fields]
    header += [f"element face {len(mesh.faces)}", "property list uchar int vertex_indices", "end_header"]
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(faces.tobytes())


def read_mesh(path: str | Path) -> Mesh:
    """Read a PLY (or any format trimesh reads) into a :class:`Mesh`, keeping vertex order.

    Vertex colours and per-vertex texture coordinates (with the texture image
    named by the PLY's ``TextureFile`` comment) are kept when present.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: model file not found")
    try:
        tm = trimesh.load(path, process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types for bad files
        raise DatasetError(f"{path}: cannot read mesh: {type(exc).__name__}: {exc}") from exc
    if len(tm.faces) == 0:
        raise DatasetError(f"{path}: mesh has no faces")
    vertices = np.asarray(tm.vertices, dtype=np.float32)
    normals = None
    ply_header = path.read_bytes()[:4096].split(b"end_header")[0] if path.suffix.lower() == ".ply" else b""
    if b"property float nx" in ply_header or b"property double nx" in ply_header:
        normals = np.asarray(tm.vertex_normals, dtype=np.float32)
    colors = uv = texture = None
    visual = tm.visual
    if getattr(visual, "kind", None) == "texture" and getattr(visual, "uv", None) is not None:
        image = getattr(visual.material, "image", None)
        if image is None:
            image = getattr(visual.material, "baseColorTexture", None)
        if image is not None and len(visual.uv) == len(vertices):
            texture = np.asarray(image.convert("RGB"), dtype=np.uint8)
            uv = np.asarray(visual.uv, dtype=np.float32)
    elif getattr(visual, "kind", None) == "vertex":
        colors = np.asarray(visual.vertex_colors, dtype=np.uint8)[:, :3]
    return Mesh(vertices, np.asarray(tm.faces, dtype=np.int32), normals, colors, uv, texture)


_PLY_SCALARS = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
                "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
                "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def read_vertices(path: str | Path) -> np.ndarray:
    """(N, 3) float32 vertex positions of a mesh file, in the file's order.

    A binary PLY whose first element is its vertices (BOP's layout) is read
    directly, without trimesh (whose import takes about a second); any other
    file goes through :func:`read_mesh`.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: model file not found")
    if path.suffix.lower() == ".ply":
        with open(path, "rb") as fh:
            head = fh.read(65536)
        end = head.find(b"end_header")
        lines = head[:end].decode("ascii", "replace").splitlines() if end > 0 else []
        order = {"format binary_little_endian 1.0": "<", "format binary_big_endian 1.0": ">"}
        fmt = next((order[ln.strip()] for ln in lines if ln.strip() in order), None)
        elements = [ln.split() for ln in lines if ln.startswith(("element ", "property "))]
        fields, count = [], None
        if fmt and elements and elements[0][:2] == ["element", "vertex"]:
            count = int(elements[0][2])
            for words in elements[1:]:
                if words[0] == "element":
                    break
                if len(words) != 3 or words[1] not in _PLY_SCALARS:
                    count = None  # a list property in the vertex element: leave it to trimesh
                    break
                fields.append((words[2], fmt + _PLY_SCALARS[words[1]]))
        names = [f[0] for f in fields]
        if count is not None and {"x", "y", "z"} <= set(names):
            start = end + len(b"end_header")
            start += 2 if head[start:start + 2] == b"\r\n" else 1
            dtype = np.dtype(fields)
            data = np.fromfile(path, dtype=dtype, count=count, offset=start)
            if len(data) != count:
                raise DatasetError(f"{path}: file ends after {len(data)} of its {count} vertices")
            return np.stack([data["x"], data["y"], data["z"]], axis=1).astype(np.float32)
    return read_mesh(path).vertices
