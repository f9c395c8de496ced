import torch

from model.body import CapsuleBody
from model.data import omomo, procedural
from model.data.windows import make_windows, mirror, rotate_z, split_by_sequence
from model.geometry import marker_object_distance, object_points_world
from model.hoi import JOINT, WINDOW, Motion


def test_split_by_sequence_on_real_names(data_root):
    files = sorted((data_root / "omomo/sequences").glob("*.pt"))
    names = [f.stem for f in files]
    objects = [omomo.object_name_of(f) for f in files]
    split = split_by_sequence(names, objects)
    assert not set(split["train"]) & set(split["val"])
    assert sorted(split["train"] + split["val"]) == sorted(names)
    for o in set(objects):
        assert any(o in n for n in split["val"]) and any(o in n for n in split["train"])


def test_windows_cover_sequences():
    seqs = [procedural.carry(frames=50), procedural.push(frames=40)]
    w = make_windows(seqs, stride=5)
    assert len(w) == 4 + 2  # starts 0..15 and 0..5
    assert w.motion.frames == WINDOW
    torch.testing.assert_close(w.motion.joints[1], seqs[0].joints[5:40])


def _contact_distances(m, pts):
    body = CapsuleBody()
    return marker_object_distance(body.markers(m.joints), object_points_world(m, pts))


def test_mirror_keeps_physics_and_is_an_involution():
    s = procedural.carry(frames=20, heading=0.4)
    m = Motion.from_sequences([s])
    pts = torch.from_numpy(procedural.box_points((0.3, 0.33, 0.3)))[None]
    mm, mp = mirror(m, pts)
    assert torch.linalg.det(mm.object_rotation).sub(1).abs().max() < 1e-5
    # The left wrist of the mirror is the mirrored right wrist.
    torch.testing.assert_close(mm.joints[..., JOINT["l_wrist"], 1],
                               -m.joints[..., JOINT["r_wrist"], 1])
    d0 = _contact_distances(m, pts).min(-1).values
    d1 = _contact_distances(mm, mp).min(-1).values
    torch.testing.assert_close(d0, d1, atol=2e-3, rtol=0)
    back, bp = mirror(mm, mp)
    torch.testing.assert_close(back.joints, m.joints)
    torch.testing.assert_close(bp, pts)


def test_rotate_z_keeps_distances():
    m = Motion.from_sequences([procedural.push(frames=20)])
    pts = torch.from_numpy(procedural.box_points((0.4, 0.5, 0.6)))[None]
    r = rotate_z(m, torch.tensor([2.0]))
    # float32 cdist (matrix-product form) is accurate to a few 1e-4 m here
    torch.testing.assert_close(_contact_distances(r, pts), _contact_distances(m, pts),
                               atol=1e-3, rtol=0)
