"""The client's past readers and exports (issue 12), on real files of the shared data and on
broken ones; the ``.glb`` read back by an independent reader (pygltflib), the GIF's frames
counted by Pillow."""

import json
import zipfile

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from interdiff_client import (
    Forecast,
    Past,
    PastError,
    read_behave,
    read_joints,
    read_npz,
    read_omomo,
)
from interdiff_client.export import read_obj, render, to_glb
from interdiff_client.readers import TO_Z_UP, load_tensor_file
from model.data import omomo
from model.hoi import SMPL_PARENTS
from tests.servers import ROOT

TAKE = "omomo/sequences/sub8_largebox_000.pt"


def test_omomo_reader_matches_the_training_loader_without_torch(data_root):
    past = read_omomo(data_root / TAKE, start=100, frames=12)
    s = omomo.load_sequence(data_root / TAKE)  # the model's loader (torch.load)
    assert past.joints.shape == (12, 22, 3)
    np.testing.assert_array_equal(past.joints, s.joints[100:112].double().numpy())
    np.testing.assert_array_equal(past.object_rotation, s.object_rotation[100:112].double())
    np.testing.assert_array_equal(past.object_translation,
                                  s.object_translation[100:112].double())
    raw = torch.load(data_root / TAKE, weights_only=True).detach().numpy()
    np.testing.assert_array_equal(load_tensor_file(data_root / TAKE), raw)


def test_omomo_reader_refuses_broken_files(data_root, tmp_path):
    cut = tmp_path / "cut.pt"
    cut.write_bytes((data_root / TAKE).read_bytes()[:5000])
    with pytest.raises(PastError, match="cut.pt: not a readable torch tensor file"):
        read_omomo(cut)
    wrong = tmp_path / "wrong.pt"
    torch.save(torch.zeros(20, 7), wrong)
    with pytest.raises(PastError, match=r"expected shape \(T, 591\)"):
        read_omomo(wrong)
    code = tmp_path / "code.pt"  # a pickle that would call a function: never run
    with zipfile.ZipFile(code, "w") as z:
        z.writestr("code/data.pkl", b"cos\nsystem\n(S'echo hi'\ntR.")
    with pytest.raises(PastError, match="not part of a tensor file"):
        read_omomo(code)
    with pytest.raises(PastError, match="frames 125..134 asked, it has 129"):
        read_omomo(data_root / TAKE, start=125)


def test_npz_reader_round_trip_and_errors(data_root, tmp_path):
    past = read_omomo(data_root / TAKE, start=40, frames=15)
    np.savez(tmp_path / "past.npz", joints=past.joints, object_rotation=past.object_rotation,
             object_translation=past.object_translation)
    back = read_npz(tmp_path / "past.npz", start=5)
    np.testing.assert_array_equal(back.joints, past.joints[5:])
    np.savez(tmp_path / "nokey.npz", joints=past.joints, object_rotation=past.object_rotation)
    with pytest.raises(PastError, match="missing array 'object_translation'"):
        read_npz(tmp_path / "nokey.npz")
    np.savez(tmp_path / "short.npz", joints=past.joints[:4],
             object_rotation=past.object_rotation[:4],
             object_translation=past.object_translation[:4])
    with pytest.raises(PastError, match="4 frames; the service needs at least 10"):
        read_npz(tmp_path / "short.npz")
    bad = past.joints.copy()
    bad[3, 4, 1] = np.nan
    np.savez(tmp_path / "nan.npz", joints=bad, object_rotation=past.object_rotation,
             object_translation=past.object_translation)
    with pytest.raises(PastError, match="joints: holds NaN"):
        read_npz(tmp_path / "nan.npz")
    (tmp_path / "text.npz").write_text("not a zip")
    with pytest.raises(PastError, match="text.npz: not a readable .npz"):
        read_npz(tmp_path / "text.npz")


@pytest.mark.parametrize("up", ["y", "-y"])
def test_joints_reader_turns_other_axes_z_up(data_root, up):
    """A real past written in another up-axis convention (and in cm) reads back as the z-up
    original: joints, and the object's points in the world (R p + t)."""
    past = read_omomo(data_root / TAKE, start=60, frames=10)
    c = Rotation.from_matrix(TO_Z_UP[up]).inv()  # z up -> the file's axes
    joints = c.apply(past.joints.reshape(-1, 3)).reshape(past.joints.shape) * 100
    rot = (c * Rotation.from_quat(past.object_rotation)).as_quat()
    trans = c.apply(past.object_translation) * 100
    back = read_joints(joints, rot, trans, up=up, units="cm")
    np.testing.assert_allclose(back.joints, past.joints, atol=1e-9)
    p = np.array([0.3, -0.2, 0.1])
    world = Rotation.from_quat(past.object_rotation).apply(p) + past.object_translation
    again = Rotation.from_quat(back.object_rotation).apply(p) + back.object_translation
    np.testing.assert_allclose(again, world, atol=1e-9)
    with pytest.raises(PastError, match="up: expected one of"):
        read_joints(joints, rot, trans, up="x")
    with pytest.raises(PastError, match=r"joints: expected H x 22 x 3, got \(10, 21, 3\)"):
        read_joints(joints[:, :21], rot, trans)


SMPLH_PARENTS = list(SMPL_PARENTS) + [
    20, 22, 23, 20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35,
    21, 37, 38, 21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50]


def _write_smplh(path, rest):
    """A tiny SMPL-H-format model: one vertex per joint, joints regressed one to one."""
    v = rest.shape[0]
    np.savez(path, v_template=rest, shapedirs=np.zeros((v, 3, 10)),
             posedirs=np.zeros((v, 3, 51 * 9)), J_regressor=np.eye(52),
             weights=np.eye(52), kintree_table=np.stack([SMPLH_PARENTS, np.arange(52)]),
             f=np.array([[0, 1, 2]]), hands_componentsl=np.eye(45), hands_componentsr=np.eye(45),
             hands_meanl=np.zeros(45), hands_meanr=np.zeros(45))


def test_behave_reader_with_small_smplh_files(tmp_path):
    pytest.importorskip("smplx")
    rng = np.random.default_rng(0)
    rest = rng.normal(size=(52, 3)) * 0.3
    model = tmp_path / "SMPLH_MALE.npz"
    _write_smplh(model, rest)
    seq = tmp_path / "Date01_Sub01_boxsmall_hand"
    seq.mkdir()
    t = 12
    poses = np.zeros((t, 156))
    poses[1, :3] = [0.0, np.pi / 2, 0.0]  # frame 1: the root turned 90 degrees about y
    trans = np.zeros((t, 3))
    trans[1] = [1.0, 2.0, 3.0]
    angles = np.zeros((t, 3))
    angles[1] = [0.0, 0.0, np.pi / 3]
    np.savez(seq / "smpl_fit_all.npz", poses=poses, betas=np.zeros((t, 10)), trans=trans,
             frame_times=np.arange(t))
    np.savez(seq / "object_fit_all.npz", angles=angles, trans=trans, frame_times=np.arange(t))
    past = read_behave(seq, model, frames=None)
    c = TO_Z_UP["-y"]  # BEHAVE's camera frame is y down
    assert past.joints.shape == (t, 22, 3)
    np.testing.assert_allclose(past.joints[0], rest[:22] @ c.T, atol=1e-5)
    r = Rotation.from_rotvec([0, np.pi / 2, 0]).as_matrix()
    expected = ((rest[:22] - rest[0]) @ r.T + rest[0] + trans[1]) @ c.T
    np.testing.assert_allclose(past.joints[1], expected, atol=1e-5)
    np.testing.assert_allclose(past.object_translation[1], trans[1] @ c.T, atol=1e-9)
    obj = Rotation.from_matrix(c) * Rotation.from_rotvec(angles[1])
    np.testing.assert_allclose(Rotation.from_quat(past.object_rotation[1]).as_matrix(),
                               obj.as_matrix(), atol=1e-9)
    with pytest.raises(PastError, match="SMPL-H model files"):
        read_behave(seq, tmp_path / "missing")
    (seq / "object_fit_all.npz").unlink()
    np.savez(seq / "object_fit_all.npz", angles=angles[:, :2], trans=trans)
    with pytest.raises(PastError, match=r"angles should be \(T, 3\)"):
        read_behave(seq, model)


def _forecast(data_root, samples=2, future=30) -> Forecast:
    """A real past and, as its 'forecast', the take's real next frames (a second sample
    shifted 10 cm), with per-window diagnostics as the service sends them."""
    past = read_omomo(data_root / TAKE, start=80, frames=10)
    fut = read_omomo(data_root / TAKE, start=90, frames=future)
    shift = np.array([0.1, 0, 0]) * np.arange(samples)[:, None]  # (S, 3)
    j = fut.joints[None] + shift[:, None, None]
    t = fut.object_translation[None] + shift[:, None]
    r = np.broadcast_to(fut.object_rotation, (samples, future, 4)).copy()
    plaus = {"hand_contact": True, "contact_marker": "r_palm"}
    windows = [{"index": i, "first_frame": 25 * i, "frames": min(25, future - 25 * i),
                "plausibility": [plaus] * samples} for i in range((future + 24) // 25)]
    return Forecast(j, r, t, windows, {"consensus_sample": samples - 1, "samples": samples}, past,
                    "obj_test")


def _accessor(gltf, blob: bytes, index: int) -> np.ndarray:
    """An accessor's floats, read from the binary chunk by the glTF spec (not the writer)."""
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[acc.type]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    data = np.frombuffer(blob, dtype=np.float32, count=acc.count * width, offset=start)
    return data.reshape(acc.count, width)


def test_glb_round_trip_with_an_independent_reader(data_root, tmp_path):
    pygltflib = pytest.importorskip("pygltflib")
    f = _forecast(data_root)
    mesh = read_obj(data_root / "omomo/objects/largebox/largebox.obj")
    path = to_glb(f, tmp_path / "forecast.glb", mesh=mesh)
    gltf = pygltflib.GLTF2().load(str(path))
    blob = gltf.binary_blob()
    assert len(gltf.scenes) == 2 and gltf.scenes[gltf.scene].name == "consensus 1"
    past_frames = len(f.past)
    for scene, s in zip(gltf.scenes, (1, 0), strict=True):
        anim = next(a for a in gltf.animations if a.name == scene.name)
        by_target = {(gltf.nodes[c.target.node].name, c.target.path): anim.samplers[c.sampler]
                     for c in anim.channels}
        times = _accessor(gltf, blob, by_target[("r_wrist", "translation")].input)[:, 0]
        np.testing.assert_allclose(times, np.arange(past_frames + 30) / 30, atol=1e-6)
        wrist = _accessor(gltf, blob, by_target[("r_wrist", "translation")].output)
        np.testing.assert_allclose(wrist[past_frames:], f.joints[s, :, 21], atol=1e-6)
        np.testing.assert_allclose(wrist[:past_frames], f.past.joints[:, 21], atol=1e-6)
        obj_t = _accessor(gltf, blob, by_target[("object", "translation")].output)
        np.testing.assert_allclose(obj_t[past_frames:], f.object_translation[s], atol=1e-6)
        obj_r = _accessor(gltf, blob, by_target[("object", "rotation")].output)
        q = f.object_rotation[s] / np.linalg.norm(f.object_rotation[s], axis=-1, keepdims=True)
        np.testing.assert_allclose(obj_r[past_frames:], q, atol=1e-6)
    # The object's mesh went in as it is: its vertex count and bounds.
    obj_mesh = gltf.meshes[next(n.mesh for n in gltf.nodes if n.name == "object")]
    pos = gltf.accessors[obj_mesh.primitives[0].attributes.POSITION]
    assert pos.count == len(mesh[0])
    np.testing.assert_allclose(pos.min, mesh[0].min(0), atol=1e-6)


def test_gif_has_one_image_per_frame(data_root, tmp_path):
    pytest.importorskip("matplotlib")
    from PIL import Image, ImageSequence

    f = _forecast(data_root, samples=1, future=10)
    path = render(f, tmp_path / "forecast.gif", fps=10)
    # Iterating seeks one image object: copy each frame out as it comes.
    frames = [im.convert("RGB") for im in ImageSequence.Iterator(Image.open(path))]
    assert len(frames) == len(f.past) + 10
    # Past frames are drawn in grey and the forecast in colour: the images differ.
    first, last = np.asarray(frames[0], float), np.asarray(frames[-1], float)
    saturation = lambda im: float((im.max(-1) - im.min(-1)).mean())  # noqa: E731
    assert saturation(last) > saturation(first)


def test_forecast_file_round_trip(data_root, tmp_path):
    f = _forecast(data_root)
    back = Forecast.load(f.save(tmp_path / "f.npz"))
    np.testing.assert_array_equal(back.joints, f.joints)
    np.testing.assert_array_equal(back.past.joints, f.past.joints)
    assert back.consensus == 1 and back.windows == json.loads(json.dumps(f.windows))
    assert isinstance(back.past, Past) and back.object_id == "obj_test"


def test_fetch_examples_from_a_local_copy(data_root, tmp_path):
    """The command a user without the shared folder runs, against a local copy as its source:
    every file arrives verified, a second run keeps them, a changed source file is refused."""
    from interdiff_client.example_data import FILES, FetchError, fetch

    paths = fetch(tmp_path / "omomo", source=str(data_root / "omomo"))
    assert sorted(p.relative_to(tmp_path / "omomo").as_posix() for p in paths) == sorted(FILES)
    assert read_omomo(tmp_path / "omomo/sequences/sub8_largebox_000.pt").joints.shape[1] == 22
    assert "CC BY-NC-SA 4.0" in (tmp_path / "omomo/LICENCE.txt").read_text()
    assert fetch(tmp_path / "omomo", source=str(tmp_path / "nowhere")) == paths  # kept
    changed = tmp_path / "changed"
    for rel in FILES:
        (changed / rel).parent.mkdir(parents=True, exist_ok=True)
        (changed / rel).write_bytes((data_root / "omomo" / rel).read_bytes())
    (changed / "humanoid.xml").write_text("<mujoco/>")
    with pytest.raises(FetchError, match=r"humanoid.xml: SHA-256 .* \(refused\)"):
        fetch(tmp_path / "other", source=str(changed))
    assert not (tmp_path / "other/humanoid.xml").exists()


def test_mp4_has_one_image_per_frame(data_root, tmp_path):
    pytest.importorskip("matplotlib")
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    f = _forecast(data_root, samples=1, future=10)
    path = render(f, tmp_path / "forecast.mp4", fps=10)
    frames, seconds = imageio_ffmpeg.count_frames_and_secs(str(path))
    assert frames == len(f.past) + 10 and seconds == pytest.approx(2.0, abs=0.15)


def test_glb_passes_the_khronos_validator(data_root, tmp_path):
    """What Blender's and three.js's importers expect is the glTF 2.0 specification: the
    official validator (npm gltf-validator, installed by .ci/run) reports no error and no
    warning, for the object as a mesh and as points."""
    import shutil
    import subprocess

    tool = ROOT / "tests/tools/gltf-validator"
    if shutil.which("node") is None or not (tool / "node_modules/gltf-validator").is_dir():
        pytest.skip("the glTF validator is not installed (npm ci --prefix "
                    "tests/tools/gltf-validator; .ci/run does)")
    f = _forecast(data_root)
    mesh = read_obj(data_root / "omomo/objects/largebox/largebox.obj")
    for name, kw in (("mesh", {"mesh": mesh}), ("points", {"points": mesh[0][:200]})):
        path = to_glb(f, tmp_path / f"{name}.glb", **kw)
        out = subprocess.run(["node", str(tool / "validate.js"), str(path)], text=True,
                             capture_output=True, timeout=60, check=True).stdout
        issues = json.loads(out)
        assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]
