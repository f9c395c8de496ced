"""What an uploaded mesh file says about its own size, read before any parser runs.

A small file can describe a huge amount of work: an OBJ with millions of short face lines,
a GLB whose nodes instance one mesh thousands of times or nest thousands deep, a PLY header
that announces a billion vertices. ``refusal`` reads only the counts each format
declares (or counts its records, where it declares none) and refuses files over the limits,
so that the parser is only ever given work of a bounded size. It is a first line: the
service also runs parsing and derivation in a worker process with a time and memory limit.
"""

from __future__ import annotations

import json
import re
import struct

MAX_GLB_NODES = 1024
MAX_GLB_PRIMITIVES = 256
MAX_GLB_DEPTH = 32
_PLY_ELEMENT = re.compile(rb"^element\s+(\w+)\s+(\d+)\s*$", re.MULTILINE)


class _Refused(Exception):
    pass


def _refuse(message: str) -> None:
    raise _Refused(message)


def refusal(data: bytes, file_type: str, max_vertices: int) -> str | None:
    """Why the file is refused (it declares more than the limits allow, or no counts can be
    read where its format has them), or None."""
    try:
        _check_counts(data, file_type, max_vertices)
    except _Refused as e:
        return str(e)
    return None


def _check_counts(data: bytes, file_type: str, max_vertices: int) -> None:
    max_faces = 2 * max_vertices + 4  # a closed triangle mesh has about twice as many faces
    if file_type == "obj":
        vertices = data.count(b"\nv ") + data.startswith(b"v ")
        faces = data.count(b"\nf ") + data.startswith(b"f ")
        _check(vertices, faces, max_vertices, max_faces)
    elif file_type == "ply":
        end = data.find(b"end_header", 0, 64 * 1024)
        if not data.startswith(b"ply") or end < 0:
            _refuse("not a PLY file (no 'ply' ... 'end_header' header in the first 64 KiB)")
        counts = {k.decode(): int(v) for k, v in _PLY_ELEMENT.findall(data[:end])}
        _check(counts.get("vertex", 0), counts.get("face", 0), max_vertices, max_faces)
    elif file_type == "stl":
        if data[:5].lower() == b"solid" and b"facet" in data[:4096]:
            faces = data.count(b"facet normal")
        elif len(data) >= 84:
            faces = struct.unpack_from("<I", data, 80)[0]
            if 84 + 50 * faces != len(data):
                _refuse(f"binary STL declares {faces} triangles but holds {len(data)} bytes")
        else:
            _refuse("not an STL file (shorter than the 84-byte binary header)")
        _check(3 * faces, faces, 3 * max_vertices, max_faces)
    elif file_type == "glb":
        _check_glb(data, max_vertices, max_faces)


def _check(vertices: int, faces: int, max_vertices: int, max_faces: int) -> None:
    if vertices > max_vertices:
        _refuse(f"{vertices} vertices declared, limit {max_vertices}")
    if faces > max_faces:
        _refuse(f"{faces} faces declared, limit {max_faces}")


def _check_glb(data: bytes, max_vertices: int, max_faces: int) -> None:
    """A GLB's JSON chunk: nodes, their depth, primitives, and the instanced vertex count."""
    if len(data) < 20 or data[:4] != b"glTF":
        _refuse("not a GLB file (no 'glTF' magic)")
    version, _total = struct.unpack_from("<II", data, 4)
    chunk_len, chunk_type = struct.unpack_from("<II", data, 12)
    if version != 2 or chunk_type != 0x4E4F534A or 20 + chunk_len > len(data):
        _refuse("not a glTF 2.0 binary with a JSON chunk first")
    try:
        doc = json.loads(data[20:20 + chunk_len])
        nodes = doc.get("nodes", [])
        meshes = doc.get("meshes", [])
        accessors = doc.get("accessors", [])
        if not (isinstance(nodes, list) and isinstance(meshes, list)
                and isinstance(accessors, list)):
            raise TypeError
        if len(nodes) > MAX_GLB_NODES:
            _refuse(f"{len(nodes)} nodes, limit {MAX_GLB_NODES}")
        primitives = sum(len(m.get("primitives", [])) for m in meshes)
        if primitives > MAX_GLB_PRIMITIVES:
            _refuse(f"{primitives} primitives, limit {MAX_GLB_PRIMITIVES}")
        mesh_vertices = [sum(int(accessors[p["attributes"]["POSITION"]].get("count", 0))
                             for p in m.get("primitives", []) if "POSITION" in
                             p.get("attributes", {})) for m in meshes]
        # Walk the node graph from every root, counting instances and depth; a node reached
        # twice on one path is a cycle.
        children = [n.get("children", []) for n in nodes]
        is_child = {c for cs in children for c in cs}
        stack: list[tuple[int, int, frozenset[int]]] = [
            (i, 1, frozenset()) for i in range(len(nodes)) if i not in is_child]
        vertices = visits = 0
        while stack:
            i, depth, path = stack.pop()
            visits += 1
            if depth > MAX_GLB_DEPTH or i in path or visits > MAX_GLB_NODES:
                _refuse(f"the node graph is deeper than {MAX_GLB_DEPTH}, cyclic or has over "
                        f"{MAX_GLB_NODES} node instances")
            if "mesh" in nodes[i]:
                vertices += mesh_vertices[nodes[i]["mesh"]]
            stack.extend((c, depth + 1, path | {i}) for c in children[i])
    except _Refused:
        raise
    except (ValueError, TypeError, KeyError, IndexError, AttributeError):
        _refuse("the GLB's JSON chunk is not a readable glTF document")
    _check(max(vertices, sum(mesh_vertices)), 0, max_vertices, max_faces)
