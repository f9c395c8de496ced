import numpy as np
import pytest
import torch
import trimesh

from model import binary
from model.objects import ObjectAsset, ObjectError, SDFGrid, SurfacePoints, sdf_grid, surface_points

MESHES = {
    "box": trimesh.creation.box((0.4, 0.3, 0.2)),
    "sphere": trimesh.creation.icosphere(subdivisions=3, radius=0.2),
    "offset_capsule": trimesh.creation.capsule(height=0.3, radius=0.1).apply_translation(
        [0.5, -0.2, 0.1]),
}


@pytest.mark.parametrize("name", sorted(MESHES))
def test_sdf_matches_trimesh_within_a_cell(name):
    mesh = MESHES[name]
    grid = sdf_grid(ObjectAsset.from_mesh(mesh), resolution=48)
    q = np.random.default_rng(0).uniform(grid.lo, grid.hi, (3000, 3))
    ref = -trimesh.proximity.signed_distance(mesh, q)  # trimesh: positive inside
    got = grid.query(torch.tensor(q, dtype=torch.float32)).numpy()
    assert np.abs(got - ref).max() < grid.cell
    # The sign is right everywhere farther than a cell from the surface.
    far = np.abs(ref) > grid.cell
    assert (np.sign(got[far]) == np.sign(ref[far])).all()


def test_sdf_outside_grid_stays_positive_and_grows():
    grid = sdf_grid(ObjectAsset.from_mesh(MESHES["box"]), resolution=32)
    far = torch.tensor([[2.0, 0.0, 0.0], [4.0, 0.0, 0.0]])
    d = grid.query(far)
    assert (d > 1.5).all() and d[1] > d[0] + 1.9


def test_sdf_query_is_differentiable():
    grid = sdf_grid(ObjectAsset.from_mesh(MESHES["sphere"]), resolution=32)
    p = torch.tensor([[0.1, 0.05, 0.0]], requires_grad=True)
    grid.query(p).sum().backward()
    # The gradient of a sphere's distance points away from its centre.
    assert torch.nn.functional.cosine_similarity(p.grad, p.detach()).item() > 0.9


def _hand_built_grid(negative: tuple[slice, slice, slice] | None) -> SDFGrid:
    """A 16^3 grid over [-1, 1]^3 of positive values, negative in the ``negative`` nodes."""
    values = np.random.default_rng(3).uniform(0.01, 0.5, (16, 16, 16)).astype(np.float32)
    if negative is not None:
        values[negative] = -np.random.default_rng(4).uniform(0.01, 0.5, values[negative].shape)
    return SDFGrid("hand-built", values, np.full(3, -1.0, np.float32), np.ones(3, np.float32))


@pytest.mark.parametrize("case", ["mesh", "inner nodes", "border nodes", "no negative node"])
def test_query_inside_reads_the_grid_only_where_it_can_be_negative(case):
    """``query_inside`` is ``query`` clipped at zero, bit for bit, at points inside the grid,
    on its faces, beyond it, and next to the negative nodes' box (each value the one the
    whole-set query gives), though it reads the grid only near those nodes."""
    grid = {"mesh": lambda: sdf_grid(ObjectAsset.from_mesh(MESHES["box"]), resolution=32),
            "inner nodes": lambda: _hand_built_grid((slice(5, 9), slice(6, 8), slice(7, 12))),
            "border nodes": lambda: _hand_built_grid((slice(0, 3), slice(6, 8), slice(14, 16))),
            "no negative node": lambda: _hand_built_grid(None)}[case]()
    rng = np.random.default_rng(0)
    span = grid.hi - grid.lo
    pts = [rng.uniform(grid.lo - 0.5 * span, grid.hi + 0.5 * span, (4000, 3))]
    box = grid.negative_box
    if box is not None:  # points in the box, on and just beside its faces (a cell's end)
        lo, hi, _ = box
        edge = rng.uniform(lo, hi, (2000, 3))
        axis = rng.integers(0, 3, 2000)
        side = np.where(rng.random(2000) < 0.5, lo[axis], hi[axis])
        edge[np.arange(2000), axis] = side + rng.normal(0, 1e-3, 2000) * span[axis]
        pts += [edge, rng.uniform(lo, hi, (2000, 3))]
    p = torch.tensor(np.concatenate(pts), dtype=torch.float32).reshape(4, -1, 3)
    want = grid.query(p).clamp(max=0)
    got = grid.query_inside(p)
    assert torch.equal(got, want)
    if case == "no negative node":
        assert box is None and (want == 0).all()
    else:
        assert (want < 0).sum() > 100  # the case reaches the inside
    if case == "border nodes":
        # Beyond the grid, yet inside: the box touches the border.
        assert not box[2] and (grid.query(torch.tensor([[-1.02, -0.13, 0.95]])) < 0).all()
    elif case != "no negative node":
        assert box[2]


def test_open_mesh_counts_as_shell():
    box = MESHES["box"].copy()
    box.update_faces(np.arange(len(box.faces)) > 1)  # remove two triangles: a hole
    grid = sdf_grid(ObjectAsset.from_mesh(box), resolution=32)
    centre = grid.query(torch.zeros(1, 3))
    assert centre > 0  # the fill leaks through the hole: no enclosed interior


def test_point_cloud_sdf_encloses_dense_scan():
    pts, _ = trimesh.sample.sample_surface(MESHES["box"], 4000, seed=1)
    grid = sdf_grid(ObjectAsset.from_points(pts), resolution=32)
    assert grid.query(torch.zeros(1, 3)) < -0.05
    assert grid.query(torch.tensor([[0.5, 0.0, 0.0]])) > 0.2


def test_surface_points_deterministic_and_on_surface():
    asset = ObjectAsset.from_mesh(MESHES["box"])
    a, b = surface_points(asset, 2048), surface_points(asset, 2048)
    assert a.points.shape == (2048, 3)
    np.testing.assert_array_equal(a.points, b.points)
    d = np.abs(trimesh.proximity.signed_distance(MESHES["box"], a.points))
    assert d.max() < 1e-5


def test_point_cloud_resampled_to_count():
    pts = np.random.default_rng(0).normal(size=(340, 3))
    asset = ObjectAsset.from_points(pts)
    sp = surface_points(asset, 2048)
    assert sp.points.shape == (2048, 3)
    assert {tuple(p) for p in sp.points} == {tuple(p) for p in pts.astype(np.float32)}


def test_frame_is_never_recentred():
    mesh = MESHES["offset_capsule"]
    asset = ObjectAsset.from_mesh(mesh)
    np.testing.assert_allclose(asset.bounds(), mesh.bounds, atol=1e-6)
    assert np.abs(surface_points(asset).points.mean(0) - [0.5, -0.2, 0.1]).max() < 0.01


@pytest.mark.parametrize("fmt", ["obj", "ply", "stl", "glb"])
def test_mesh_formats_load_and_ids_are_content_derived(fmt):
    data = MESHES["box"].export(file_type=fmt)
    data = data.encode() if isinstance(data, str) else data
    a = ObjectAsset.from_mesh_bytes(data, fmt)
    b = ObjectAsset.from_mesh_bytes(data, fmt, name="other name")
    assert a.object_id == b.object_id and a.object_id.startswith("obj_")
    assert len(a.faces) == 12
    other = ObjectAsset.from_mesh_bytes(
        MESHES["sphere"].export(file_type=fmt) if fmt != "obj"
        else MESHES["sphere"].export(file_type=fmt).encode(), fmt)
    assert other.object_id != a.object_id


@pytest.mark.parametrize("data,fmt,message", [
    (b"not a mesh at all", "ply", "not a readable|no triangles"),
    (b"v 0 0 0\nv 1 0 0\n", "obj", "no triangles|too few|not a readable"),
    (b"whatever", "fbx", "not one of"),
])
def test_bad_meshes_rejected(data, fmt, message):
    with pytest.raises(ObjectError, match=message):
        ObjectAsset.from_mesh_bytes(data, fmt)


def test_bad_points_rejected():
    with pytest.raises(ObjectError, match="non-finite"):
        ObjectAsset.from_points(np.full((10, 3), np.nan))
    with pytest.raises(ObjectError, match="expected"):
        ObjectAsset.from_points(np.zeros((10, 2)))


def test_vertex_limit():
    data = MESHES["sphere"].export(file_type="ply")
    with pytest.raises(ObjectError, match="limit"):
        ObjectAsset.from_mesh_bytes(data, "ply", max_vertices=10)


def test_serialisation_round_trips():
    asset = ObjectAsset.from_mesh(MESHES["box"], name="box")
    back = ObjectAsset.from_bytes(asset.to_bytes())
    assert back.object_id == asset.object_id and back.name == "box"
    np.testing.assert_array_equal(back.faces, asset.faces)
    sp = surface_points(asset, 256)
    np.testing.assert_array_equal(SurfacePoints.from_bytes(sp.to_bytes()).points, sp.points)
    grid = sdf_grid(asset, resolution=16)
    raw = grid.to_bytes()
    assert b"pickle" not in raw and raw[:4] == binary.MAGIC
    g2 = SDFGrid.from_bytes(raw)
    np.testing.assert_array_equal(g2.values, grid.values)
    np.testing.assert_array_equal(g2.lo, grid.lo)
    # Compact: the raw float32 grid plus a small header.
    assert len(raw) < grid.values.nbytes + 1024


def test_bad_bundles_rejected():
    raw = sdf_grid(ObjectAsset.from_mesh(MESHES["box"]), resolution=16).to_bytes()
    with pytest.raises(binary.FormatError, match="truncated"):
        SDFGrid.from_bytes(raw[:-10])
    with pytest.raises(binary.FormatError, match="magic"):
        SDFGrid.from_bytes(b"XXXX" + raw[4:])
    with pytest.raises(binary.FormatError, match="expected surface_points"):
        SurfacePoints.from_bytes(raw)


def test_real_open_meshes(data_root):
    mesh_path = data_root / "omomo/objects/largebox/largebox.obj"
    asset = ObjectAsset.from_file(mesh_path)
    assert not asset.trimesh().is_watertight
    grid = sdf_grid(asset, resolution=32)
    pts = np.load(data_root / "omomo/objects/largebox/sample_points.npy")
    # The shipped surface points lie on the mesh surface, in the same frame.
    d = grid.query(torch.tensor(pts, dtype=torch.float32)).abs()
    assert float(d.max()) < grid.cell
