"""A forecast as an animated glTF binary (``.glb``, for Blender, three.js and any glTF viewer)
or a rendered GIF / MP4.

glTF: one scene per sample (the first scene, the default, is the consensus sample), each with
22 joint nodes (small spheres, named by ``JOINT_NAMES``) and the object (its mesh, or its
points, or a 10 cm cube standing for its frame) as nodes with animated translations (and the
object's rotation), at 30 fps, the past frames first. The data stays in the service's z-up
metres under a root node that turns it into glTF's y-up, so a channel's values are the
forecast's own numbers. Render: matplotlib, a fixed camera that keeps the person and the
object in view, the past in grey and the future in colour, the hand marker in contact (the
window's diagnostics) drawn larger.
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np

from interdiff_client.forecast import BONES, FPS, JOINT_NAMES, Forecast

JOINT_RADIUS = 0.03  # metres
CUBE = 0.1
# The root node's rotation: -90 degrees about x takes the service's z up to glTF's y up.
Z_UP_TO_Y_UP = (-math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))
SAMPLE_COLOURS = ((0.90, 0.30, 0.20), (0.20, 0.50, 0.90), (0.20, 0.70, 0.30),
                  (0.80, 0.50, 0.10), (0.60, 0.30, 0.80), (0.10, 0.70, 0.70))


class ExportError(ValueError):
    pass


def read_obj(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and triangles (F, 3) of a Wavefront OBJ (polygons fanned); other mesh
    formats through trimesh when it is installed."""
    path = Path(path)
    if path.suffix.lower() != ".obj":
        try:
            import trimesh
        except ImportError:
            raise ExportError(f"{path.name}: only .obj is read without trimesh "
                              "(pip install trimesh)") from None
        m = trimesh.load(path, force="mesh")
        return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)
    verts, faces = [], []
    for line in path.read_text(errors="replace").splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            verts.append([float(v) for v in parts[1:4]])
        elif parts[0] == "f":
            idx = [int(p.split("/")[0]) for p in parts[1:]]
            idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
            faces += [[idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1)]
    if not verts or not faces:
        raise ExportError(f"{path.name}: no vertices or faces")
    return np.asarray(verts, float), np.asarray(faces, np.int64)


def _sphere(radius: float) -> tuple[np.ndarray, np.ndarray]:
    """An icosahedron: 12 vertices, 20 faces."""
    p = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p],
                  [0, -1, -p], [0, 1, -p], [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]],
                 float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                  [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                  [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                  [8, 6, 7], [9, 8, 1]])
    return v / np.linalg.norm(v, axis=1, keepdims=True) * radius, f


def _cube(size: float) -> tuple[np.ndarray, np.ndarray]:
    h = size / 2
    v = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)], float)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


class _Builder:
    """glTF 2.0 JSON and one binary buffer, built up accessor by accessor."""

    def __init__(self) -> None:
        self.blob = bytearray()
        self.gltf: dict = {"asset": {"version": "2.0", "generator": "interdiff-client"},
                           "buffers": [], "bufferViews": [], "accessors": [], "meshes": [],
                           "materials": [], "nodes": [], "scenes": [], "animations": []}

    def accessor(self, data: np.ndarray, kind: str, target: int | None = None) -> int:
        """Append ``data`` (float32 or uint32) as an accessor of ``kind`` (SCALAR, VEC3...)."""
        is_index = data.dtype.kind in "iu"
        arr = np.ascontiguousarray(data, dtype=np.uint32 if is_index else np.float32)
        while len(self.blob) % 4:
            self.blob.append(0)
        view = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": arr.nbytes}
        if target is not None:
            view["target"] = target
        self.blob += arr.tobytes()
        self.gltf["bufferViews"].append(view)
        width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[kind]
        flat = arr.reshape(-1, width)
        acc = {"bufferView": len(self.gltf["bufferViews"]) - 1, "count": len(flat),
               "componentType": 5125 if is_index else 5126, "type": kind}
        if not is_index:
            acc["min"], acc["max"] = flat.min(0).tolist(), flat.max(0).tolist()
        self.gltf["accessors"].append(acc)
        return len(self.gltf["accessors"]) - 1

    def material(self, rgb: tuple[float, float, float], name: str) -> int:
        self.gltf["materials"].append({"name": name, "pbrMetallicRoughness": {
            "baseColorFactor": [*rgb, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.8}})
        return len(self.gltf["materials"]) - 1

    def mesh(self, verts: np.ndarray, faces: np.ndarray | None, material: int,
             name: str) -> int:
        prim: dict = {"attributes": {"POSITION": self.accessor(verts, "VEC3", 34962)},
                      "material": material}
        if faces is None:
            prim["mode"] = 0  # POINTS
        else:
            prim["indices"] = self.accessor(faces.reshape(-1), "SCALAR", 34963)
        self.gltf["meshes"].append({"name": name, "primitives": [prim]})
        return len(self.gltf["meshes"]) - 1

    def node(self, **node) -> int:
        self.gltf["nodes"].append(node)
        return len(self.gltf["nodes"]) - 1

    def glb(self) -> bytes:
        self.gltf["buffers"] = [{"byteLength": len(self.blob)}]
        if not self.gltf["animations"]:
            del self.gltf["animations"]
        text = json.dumps(self.gltf, separators=(",", ":")).encode()
        text += b" " * (-len(text) % 4)
        blob = bytes(self.blob) + b"\0" * (-len(self.blob) % 4)
        body = (struct.pack("<II", len(text), 0x4E4F534A) + text
                + struct.pack("<II", len(blob), 0x004E4942) + blob)
        return struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body


def _timeline(f: Forecast) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S, T, 22, 3), (S, T, 4), (S, T, 3): the past (when known) then each sample's future."""
    j, r, t = f.joints, f.object_rotation, f.object_translation
    if f.past is not None:
        s = f.samples
        j = np.concatenate([np.broadcast_to(f.past.joints, (s, *f.past.joints.shape)), j], 1)
        r = np.concatenate([np.broadcast_to(f.past.object_rotation,
                                            (s, *f.past.object_rotation.shape)), r], 1)
        t = np.concatenate([np.broadcast_to(f.past.object_translation,
                                            (s, *f.past.object_translation.shape)), t], 1)
    r = r / np.linalg.norm(r, axis=-1, keepdims=True)
    return j, r, t


def to_glb(f: Forecast, path: str | Path, mesh: tuple[np.ndarray, np.ndarray] | None = None,
           points: np.ndarray | None = None) -> Path:
    """Write ``f`` as an animated ``.glb``; the object as ``mesh`` (vertices, faces), else
    ``points`` (P, 3), else a 10 cm cube, all in the object's own frame."""
    joints, rot, trans = _timeline(f)
    frames = joints.shape[1]
    b = _Builder()
    times = b.accessor(np.arange(frames, dtype=np.float32) / FPS, "SCALAR")
    if mesh is not None:
        obj_geom: tuple[np.ndarray, np.ndarray | None] = mesh
    elif points is not None:
        obj_geom = (np.asarray(points, float).reshape(-1, 3), None)
    else:
        obj_geom = _cube(CUBE)
    obj_mesh = b.mesh(obj_geom[0], obj_geom[1], b.material((0.75, 0.65, 0.45), "object"),
                      "object")
    order = [f.consensus, *[s for s in range(f.samples) if s != f.consensus]]
    sphere = _sphere(JOINT_RADIUS)
    for s in order:
        colour = SAMPLE_COLOURS[s % len(SAMPLE_COLOURS)]
        joint_mesh = b.mesh(*sphere, b.material(colour, f"sample {s}"), f"joint, sample {s}")
        channels, samplers, children = [], [], []

        def animate(node: int, path_: str, values: np.ndarray, kind: str,
                    samplers: list = samplers, channels: list = channels) -> None:
            samplers.append({"input": times, "output": b.accessor(values, kind),
                             "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1,
                             "target": {"node": node, "path": path_}})

        for k, name in enumerate(JOINT_NAMES):
            n = b.node(name=name, mesh=joint_mesh, translation=joints[s, 0, k].tolist())
            animate(n, "translation", joints[s, :, k], "VEC3")
            children.append(n)
        n = b.node(name="object", mesh=obj_mesh, translation=trans[s, 0].tolist(),
                   rotation=rot[s, 0].tolist())
        animate(n, "translation", trans[s], "VEC3")
        animate(n, "rotation", rot[s], "VEC4")
        children.append(n)
        root = b.node(name=f"sample {s} (z up)", rotation=list(Z_UP_TO_Y_UP),
                      children=children)
        label = "consensus" if s == f.consensus else "sample"
        b.gltf["scenes"].append({"name": f"{label} {s}", "nodes": [root]})
        b.gltf["animations"].append({"name": f"{label} {s}", "channels": channels,
                                     "samplers": samplers})
    b.gltf["scene"] = 0
    b.gltf["extras"] = {"fps": FPS, "past_frames": 0 if f.past is None else len(f.past),
                        "object_id": f.object_id, "samples_in_scene_order": order}
    path = Path(path)
    path.write_bytes(b.glb())
    return path


def _contact_joint(f: Forecast, frame: int, s: int) -> int | None:
    """The wrist on the side of the hand marker in contact at future ``frame``, if any."""
    for w in f.windows:
        if w["first_frame"] <= frame < w["first_frame"] + w["frames"]:
            plaus = w.get("plausibility") or []
            if s < len(plaus) and plaus[s].get("hand_contact"):
                marker = plaus[s].get("contact_marker") or ""
                return JOINT_NAMES.index("l_wrist" if marker.startswith("l_") else "r_wrist")
    return None


def render(f: Forecast, path: str | Path, samples: list[int] | None = None,
           points: np.ndarray | None = None, fps: int = FPS, dpi: int = 80) -> Path:
    """A GIF (``.gif``) or MP4 (``.mp4``) of the past (grey) and ``samples`` (default: the
    consensus sample) in colour, one image per frame, a fixed camera."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib import animation
    except ImportError:
        raise ExportError("rendering needs matplotlib and pillow: "
                          "pip install 'interdiff-client[render]'") from None
    path = Path(path)
    if path.suffix.lower() not in (".gif", ".mp4"):
        raise ExportError(f"{path.name}: render to .gif or .mp4")
    samples = [f.consensus] if samples is None else samples
    joints, rot, trans = _timeline(f)
    past = 0 if f.past is None else len(f.past)
    pts = np.asarray(points, float) if points is not None else _cube(CUBE)[0]
    # The object's points in the world at every frame: R(q) p + t.
    x, y, z, w = np.moveaxis(rot, -1, 0)
    mat = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                    2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                    2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
                   -1).reshape(*rot.shape[:-1], 3, 3)
    world = np.einsum("stij,pj->stpi", mat, pts) + trans[:, :, None]
    everything = np.concatenate([joints[samples].reshape(-1, 3),
                                 world[samples].reshape(-1, 3)])
    lo, hi = everything.min(0), everything.max(0)
    centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 0.5)
    fig = plt.figure(figsize=(5, 5), dpi=dpi)
    ax = fig.add_subplot(projection="3d")

    def draw(i: int) -> None:
        ax.cla()
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(0, 2 * half)
        ax.set_box_aspect((1, 1, 1))  # equal metres on every axis
        ax.view_init(elev=20, azim=-60)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        in_past = i < past
        ax.set_title(f"past frame {i - past + 1}" if in_past else f"forecast +{i - past + 1}")
        for s in samples:
            colour = "0.55" if in_past else SAMPLE_COLOURS[s % len(SAMPLE_COLOURS)]
            jj = joints[s, i]
            for a, c in BONES:
                ax.plot(*zip(jj[a], jj[c], strict=True), color=colour, lw=2)
            ax.scatter(*world[s, i].T, s=2, color="0.55" if in_past else "tab:brown")
            hand = None if in_past else _contact_joint(f, i - past, s)
            if hand is not None:
                ax.scatter(*jj[hand], s=80, color="gold", edgecolor="k", zorder=5)

    anim = animation.FuncAnimation(fig, draw, frames=joints.shape[1], interval=1000 / fps)
    if path.suffix.lower() == ".gif":
        anim.save(path, writer=animation.PillowWriter(fps=fps))
    else:
        try:
            import imageio_ffmpeg

            plt.rcParams["animation.ffmpeg_path"] = imageio_ffmpeg.get_ffmpeg_exe()
        except ImportError:
            pass  # an ffmpeg on the PATH, if any
        if not animation.FFMpegWriter.isAvailable():
            plt.close(fig)
            raise ExportError("MP4 needs ffmpeg: pip install imageio-ffmpeg, or install "
                              "ffmpeg; .gif needs nothing more")
        anim.save(path, writer=animation.FFMpegWriter(fps=fps))
    plt.close(fig)
    return path
