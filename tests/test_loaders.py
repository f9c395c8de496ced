import pickle

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from model.data import DataError, omomo, skeleton
from model.hoi import JOINT


def test_omomo_real_file(data_root):
    s = omomo.load_sequence(data_root / "omomo/sequences/sub8_largebox_000.pt")
    raw = torch.load(data_root / "omomo/sequences/sub8_largebox_000.pt", weights_only=True)
    assert s.joints.shape == (raw.shape[0], 22, 3)
    assert s.object_name == "largebox"
    # The pelvis is the root position column; the right wrist is body 36 of the 52.
    torch.testing.assert_close(s.joints[:, JOINT["pelvis"]], raw[:, 0:3].detach())
    torch.testing.assert_close(s.joints[:, JOINT["r_wrist"]],
                               raw[:, 162 + 36 * 3:162 + 37 * 3].detach())
    # Checked facts of the data README: z up (feet near the floor), contact flags 0/1.
    assert s.joints[:, JOINT["l_foot"], 2].min() > -0.05
    assert 0 < s.contact.float().mean() < 1
    # While in contact, the nearer wrist is within 20 cm of the object's points.
    pts = torch.from_numpy(omomo.load_object_points(data_root / "omomo", "largebox"))
    r = Rotation.from_quat(s.object_rotation.double().numpy()).as_matrix()
    world = torch.from_numpy(np.einsum("tij,pj->tpi", r, pts.double().numpy())) \
        + s.object_translation.double()[:, None]
    wrists = s.joints[:, [JOINT["l_wrist"], JOINT["r_wrist"]]].double()
    d = torch.cdist(wrists, world).min(-1).values.min(-1).values
    assert (d[s.contact] < 0.2).float().mean() > 0.95


def _write_omomo(path, x):
    torch.save(x, path)
    return path


def test_omomo_written_file(tmp_path):
    x = torch.zeros(5, 591)
    x[:, 162:318] = torch.arange(156, dtype=torch.float32)
    x[:, 324] = 1.0
    x[2:, 330] = 1.0
    s = omomo.load_sequence(_write_omomo(tmp_path / "subX_thing_000.pt", x))
    assert s.object_name == "thing" and len(s) == 5
    assert s.contact.tolist() == [False, False, True, True, True]
    assert s.joints[0, JOINT["l_wrist"]].tolist() == [51.0, 52.0, 53.0]  # body 17


@pytest.mark.parametrize("make,message", [
    (lambda p: p.write_bytes(b"PK\x03\x04 truncated"), "not a readable"),
    (lambda p: torch.save(torch.zeros(5, 590), p), "expected shape"),
    (lambda p: torch.save(torch.full((5, 591), float("nan")), p), "non-finite"),
    (lambda p: torch.save({"a": 1}, p), "expected a tensor"),
])
def test_omomo_bad_files(tmp_path, make, message):
    p = tmp_path / "sub1_box_000.pt"
    make(p)
    with pytest.raises(DataError, match=message):
        omomo.load_sequence(p)


def test_skeleton_real_file(data_root):
    s = skeleton.load_sequence(data_root / "hoi-skeleton/actor5_table_push_001.data")
    assert s.joints.shape == (439, 21, 3) and s.joint_layout == "skeleton21"
    # z up after conversion: the head is above the feet.
    head, foot = skeleton.SKELETON_JOINTS.index("head"), skeleton.SKELETON_JOINTS.index("a_foot")
    assert (s.joints[:, head, 2] - s.joints[:, foot, 2]).min() > 1.0
    # Key points follow the object pose from the frame-0 key points.
    kp0 = skeleton.object_points(s)
    r = Rotation.from_quat(s.object_rotation[200].double().numpy())
    world = r.apply(kp0) + s.object_translation[200].double().numpy()
    np.testing.assert_allclose(world, s.extras["object_keypoints"][200].numpy(), atol=1e-3)
    j22, mask = skeleton.to_smpl22(s)
    assert int(mask.sum()) == 15 and torch.isnan(j22[:, ~mask]).all()
    assert not torch.isnan(j22[:, mask]).any()


def test_skeleton_written_and_bad(tmp_path):
    t = 4
    good = [np.zeros((t, 63)), np.zeros(t + 1), np.tile([0, 0, 0, 0, 0, 0, 1.0], (t + 1, 1)),
            np.zeros((t, 12, 3))]
    good[0][:, 4 * 3 + 1] = 1.7  # head 1.7 m up along y
    p = tmp_path / "ok.data"
    p.write_bytes(pickle.dumps([good]))
    s = skeleton.load_sequence(p)
    assert s.joints[0, 4].tolist() == pytest.approx([0.0, 0.0, 1.7])  # y-up -> z-up
    bad = list(good)
    bad[2] = np.zeros((t, 7))
    p.write_bytes(pickle.dumps([bad]))
    with pytest.raises(DataError, match="expected joints"):
        skeleton.load_sequence(p)
    p.write_bytes(b"\x80\x04garbage")
    with pytest.raises(DataError, match="not a skeleton"):
        skeleton.load_sequence(p)


