"""Physics guidance (issue 11) on constructed cases: each term's gradient points out of the
object (or the floor, or towards the held object), guidance lowers its energy, never changes
the past frames, and with zero weights is no guidance, bit for bit; the floor lift puts a
sunken body onto the floor and carries only a held object with it; the config's steps."""

import dataclasses

import pytest
import torch
import trimesh

from model import rotations
from model.body import BONE, SURFACE_PER_CAPSULE, BodyConfig, CapsuleBody
from model.correction import CONTACT, scheduled_steps
from model.data import procedural
from model.diffusion import sampling
from model.diffusion.schedule import cosine, respace
from model.geometry import (
    SKATE_SPEED,
    ground_penetration,
    marker_object_distance,
    object_points_world,
)
from model.guidance import (
    GUIDED_CAPSULES,
    GuidanceConfig,
    GuidanceHook,
    GuidanceMode,
    Weights,
    _nearest_pair,
    carry_hands,
    energy,
    floor_clamp,
    floor_lift,
    guide_many,
    push_out,
    skating_energy,
)
from model.hoi import FEATURE_DIMS, FPS, FUTURE, JOINT, PAST, Motion
from model.nets.denoiser import CONFIGS, Condition, InteractionDenoiser
from model.objects import ObjectAsset, sdf_grid
from model.predictor import Normalizer

BODY = CapsuleBody(BodyConfig(scale_with_size=False))
HALF = 0.2


@pytest.fixture(scope="module")
def cube():
    return sdf_grid(ObjectAsset.from_mesh(trimesh.creation.box((2 * HALF,) * 3)), resolution=40)


def _cube_points() -> torch.Tensor:
    return torch.from_numpy(procedural.box_points((2 * HALF,) * 3, count=200))[None]


def _still(frames: int) -> torch.Tensor:
    first = Motion.from_sequences([procedural.untouched(frames=1)]).joints
    return first.expand(1, frames, -1, -1).clone()


def _at(joints: torch.Tensor, centre: torch.Tensor) -> tuple[torch.Tensor, Motion]:
    """The cube centred on ``centre`` (3,), its translation a leaf to differentiate."""
    t = centre.expand(1, joints.shape[1], 3).clone().requires_grad_(True)
    return t, Motion(joints, torch.eye(3).expand(1, joints.shape[1], 3, 3), t)


def _only(**w) -> Weights:
    return Weights(**{k: w.get(k, 0.0) for k in Weights.__dataclass_fields__})


def _settings(weights: Weights | None = None, **changes) -> GuidanceConfig:
    """The settings these tests' hooks guide with, unless they say: every weight 1, two
    iterations of half a Gauss-Newton step, a holding hand pulled to within CONTACT, no
    margin, reach, floor step or push."""
    return dataclasses.replace(GuidanceConfig(
        weights=weights or Weights(), iterations=2, floor=0, gap=CONTACT, margin=0.0,
        reach=0.0, rate=0.5, push=0), **changes)


def test_body_into_object_gradient_pushes_the_object_off_the_hand(cube):
    j = _still(3)
    c = BODY.capsules(j)
    hand = c.b[0, 0, BONE["l_hand"]]
    centre = hand + torch.tensor([0.05, 0.0, 0.0])  # the hand tip inside, off-centre
    t, m = _at(j, centre)
    e = energy(BODY, m, _cube_points(), cube, torch.zeros(1), _only(body_into_object=1.0)).sum()
    (g,) = torch.autograd.grad(e, t)
    assert e > 0
    step = -g[0, 0]  # descent moves the object: away from the hand
    assert torch.dot(step, centre - hand) > 0


def test_object_into_body_gradient_pushes_the_object_out_of_the_chest(cube):
    j = _still(3)
    c = BODY.capsules(j)
    chest = 0.5 * (c.a[0, 0, BONE["chest"]] + c.b[0, 0, BONE["chest"]])
    # In front of the chest: the cube's back face lies inside the chest capsule, in front of
    # its axis, so out is forwards.
    centre = chest + torch.tensor([HALF + 0.05, 0.0, 0.0])
    t, m = _at(j, centre)
    e = energy(BODY, m, _cube_points(), cube, torch.zeros(1), _only(object_into_body=1.0)).sum()
    (g,) = torch.autograd.grad(e, t)
    assert e > 0 and -g[0, 0, 0] > 0  # forwards, out of the body


def test_ground_gradient_lifts_a_body_below_the_floor(cube):
    j = _still(3)
    j[..., 2] -= 0.1
    j.requires_grad_(True)
    m = Motion(j, torch.eye(3).expand(1, 3, 3, 3), torch.full((1, 3, 3), 5.0))
    e = energy(BODY, m, _cube_points(), cube, torch.zeros(1), _only(ground=1.0)).sum()
    (g,) = torch.autograd.grad(e, j)
    assert e > 0 and (-g[..., 2]).sum() > 0 and (g[..., 2] <= 0).all()  # only upwards


def test_contact_gradient_pulls_the_held_object_to_the_hand(cube):
    j = _still(3)
    hand = BODY.capsules(j).b[0, 0, BONE["l_hand"]]
    centre = hand + torch.tensor([0.0, HALF + CONTACT + 0.2, 0.0])  # 20 cm beyond contact
    t, m = _at(j, centre)
    held = energy(BODY, m, _cube_points(), cube, torch.ones(1), _only(contact=1.0)).sum()
    (g,) = torch.autograd.grad(held, t)
    assert held > 0 and torch.dot(-g[0, 0], hand - centre) > 0
    free = energy(BODY, m, _cube_points(), cube, torch.zeros(1), _only(contact=1.0))
    assert (free == 0).all()  # no pull on an object the hand does not hold


def _every_point_energy(m: Motion, points: torch.Tensor, sdf, holding: torch.Tensor,
                        margin: float, reach: float) -> torch.Tensor:
    """``energy`` with every weight 1 (skating 0) and a gap of 0, as its docstring defines
    it, every point measured: each arm surface point's depth in the grid, each object
    point's distance to every capsule by its offset, each hand-object pair's distance."""
    wp = object_points_world(m, points)  # (B, F, P, 3)
    c = BODY.capsules(m.joints)
    arms = BODY.surface_grid(m.joints, only=GUIDED_CAPSULES, capsules=c)
    local = torch.einsum("btji,btnj->btni", m.object_rotation,
                         arms - m.object_translation[:, :, None])
    into_object = ((-sdf.query(local)).clamp(min=0) ** 2).mean((1, 2))
    ap = wp[..., :, None, :] - c.a[:, :, None]  # (B, F, P, K, 3)
    ab = (c.b - c.a)[:, :, None]
    t = ((ap * ab).sum(-1) / (ab * ab).sum(-1)).clamp(0, 1)
    d = ((ap - t[..., None] * ab).norm(dim=-1) - c.r[:, :, None]).amin(-1)  # (B, F, P)
    into_body = ((margin - d).clamp(min=0) ** 2).mean((1, 2))
    below = (c.r - torch.minimum(c.a[..., 2], c.b[..., 2])).clamp(min=0)
    hands = arms[:, :, :2 * SURFACE_PER_CAPSULE]
    near = (hands[..., :, None, :] - wp[..., None, :, :]).norm(dim=-1).flatten(-2).amin(-1)
    frames = torch.maximum(holding[:, None], (near < reach).to(near.dtype))
    return into_object + into_body + (below ** 2).mean((1, 2)) + (near ** 2 * frames).mean(1)


def _six_frame_scene(body: CapsuleBody) -> tuple[torch.Tensor, torch.Tensor]:
    """Two rows (to be one holding, one not) of a still body over six frames, float64, the
    fifth frame lowered 20 cm, and the cube's centre in each frame: around the hand, through
    the chest, 3 cm off the hand (within reach), 11 cm off it, on the floor under the lowered
    body, far away."""
    j = _still(6).double()
    c = body.capsules(j)
    hand = c.b[0, 0, BONE["l_hand"]]
    chest = 0.5 * (c.a[0, 0, BONE["chest"]] + c.b[0, 0, BONE["chest"]])
    off = torch.tensor([HALF - 0.03, 0.0, 0.0], dtype=torch.float64)
    centres = torch.stack([hand + torch.tensor([0.05, 0.03, 0.0], dtype=torch.float64),
                           chest + torch.tensor([HALF + 0.05, 0.0, 0.0], dtype=torch.float64),
                           hand + off + torch.tensor([0.06, 0.0, 0.0], dtype=torch.float64),
                           hand + off + torch.tensor([0.14, 0.0, 0.0], dtype=torch.float64),
                           torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64),
                           torch.tensor([5.0, 5.0, 1.0], dtype=torch.float64)])
    j = torch.cat([j, j])
    j[:, 4, :, 2] -= 0.2
    return j, centres


def test_energy_measuring_only_the_points_that_count_is_the_energy_of_every_point(cube):
    """The energy finds the points inside and the nearest pair without gradient and measures
    only those: its value and gradient are the every-point definition's (float64)."""
    j, centres = _six_frame_scene(BODY)
    g = torch.Generator().manual_seed(3)
    joints = (j + 0.01 * torch.randn(j.shape, generator=g, dtype=torch.float64)
              ).requires_grad_(True)
    t = (centres.expand(2, -1, -1) + 0.01 * torch.randn(2, 6, 3, generator=g,
                                                        dtype=torch.float64)
         ).requires_grad_(True)
    yaw = torch.linspace(0, 1, 6, dtype=torch.float64)
    rot = torch.zeros(6, 3, 3, dtype=torch.float64)
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = yaw.cos(), -yaw.sin(), \
        yaw.sin(), yaw.cos()
    rot[:, 2, 2] = 1
    m = Motion(joints, rot.expand(2, -1, -1, -1), t)
    points, holding = _cube_points().double().expand(2, -1, -1), torch.tensor([1.0, 0.0],
                                                                             dtype=torch.float64)
    weights = Weights(1.0, 1.0, 1.0, 1.0, 0.0)
    got = energy(BODY, m, points, cube, holding, weights, gap=0.0, margin=0.01, reach=0.05)
    want = _every_point_energy(m, points, cube, holding, margin=0.01, reach=0.05)
    got_g = torch.autograd.grad(got.sum(), (joints, t))
    want_g = torch.autograd.grad(want.sum(), (joints, t))
    torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-12)
    for a, b in zip(got_g, want_g, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-10)
    # Each term is met: an arm point inside the object, an object point inside the body, a
    # body below the floor, a holding row's gap and (in the row that does not hold) a
    # reached frame's.
    with torch.no_grad():
        for term, row in (("body_into_object", 0), ("object_into_body", 0), ("ground", 0),
                          ("contact", 0), ("contact", 1)):
            alone = energy(BODY, m, points, cube, holding, _only(**{term: 1.0}), gap=0.0,
                           reach=0.05)
            assert alone[row] > 0, term


def _two_object_scene(body: CapsuleBody, cube, dtype: torch.dtype) -> tuple:
    """The six-frame scene's two rows perturbed (joints, the object's 6D rotation and
    translation), the bodies' sizes (1 and 1.1), the cube's points, which row holds (the
    first), and two objects' grids (the cube for the first row, a smaller box for the
    second), in ``dtype``."""
    small = sdf_grid(ObjectAsset.from_mesh(trimesh.creation.box((HALF, 1.5 * HALF, HALF))),
                     resolution=40)
    j, centres = _six_frame_scene(body)
    g = torch.Generator().manual_seed(5)
    joints = (j + 0.01 * torch.randn(j.shape, generator=g, dtype=torch.float64)).to(dtype)
    t = (centres.expand(2, -1, -1)
         + 0.01 * torch.randn(2, 6, 3, generator=g, dtype=torch.float64)).to(dtype)
    sixd = (rotations.matrix_to_6d(torch.eye(3, dtype=torch.float64).expand(2, 6, 3, 3))
            + 0.3 * torch.randn(2, 6, 6, generator=g, dtype=torch.float64)).to(dtype)
    return (joints, sixd, t, torch.tensor([1.0, 1.1], dtype=dtype),
            _cube_points().to(dtype).expand(2, -1, -1), torch.tensor([1.0, 0.0], dtype=dtype),
            [(cube, torch.tensor([0])), (small, torch.tensor([1]))])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("whole_body", [False, True])
def test_the_compiled_energy_is_the_torch_formulas(cube, dtype, whole_body):
    """The compiled energy and its hand-written gradient (``body_kernels.guidance_energy``,
    what ``energy`` runs on the CPU) are the torch formulas' and autograd's, to float64 and
    float32 rounding: in the joints, the object's 6D rotation and translation and the body's
    size, every term weighted (skating too), two rows of two objects' grids (one holding),
    a body whose size scales its capsules, each term met in some frame."""
    from model import body_kernels

    body = CapsuleBody()
    joints, sixd, t, scale, points, holding, grids = _two_object_scene(body, cube, dtype)
    weights = Weights(1.0, 16.0, 1.0, 4.0, 0.5)

    def measured(compiled: bool) -> list[torch.Tensor]:
        leaves = [x.clone().requires_grad_(True) for x in (joints, sixd, t, scale)]
        m = Motion(leaves[0], rotations.sixd_to_matrix(leaves[1]), leaves[2])
        assert body_kernels.compiled(m.joints) == compiled
        e = energy(body, m, points, grids, holding, weights, leaves[3], gap=0.0,
                   margin=0.01, reach=0.05, whole_body=whole_body)
        return [e.detach(), *torch.autograd.grad(e.sum(), leaves)]

    got = measured(True)
    body_kernels.enable(False)
    try:
        want = measured(False)
    finally:
        body_kernels.enable(True)
    tight = dtype == torch.float64
    torch.testing.assert_close(got[0], want[0], rtol=1e-9 if tight else 1e-4, atol=0)
    for name, a, b in zip(("joints", "rotation", "translation", "scale"), got[1:], want[1:],
                          strict=True):
        scale_of = float(b.abs().max())
        assert scale_of > 0, name  # each input's gradient is measured, not zero
        torch.testing.assert_close(a, b, rtol=0, atol=(1e-9 if tight else 2e-4) * scale_of,
                                   msg=lambda m, name=name: f"{name}: {m}")
    # Each term is met: alone, it is above zero in both rows' sum.
    with torch.no_grad():
        m = Motion(joints, rotations.sixd_to_matrix(sixd), t)
        for term in ("body_into_object", "object_into_body", "ground", "contact"):
            alone = energy(body, m, points, grids, holding, _only(**{term: 1.0}), scale,
                           gap=0.0, margin=0.01, reach=0.05, whole_body=whole_body)
            assert float(alone.sum()) > 0, term


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("whole_body", [False, True])
def test_the_energy_s_gradient_in_the_features_is_autograds(cube, dtype, whole_body):
    """``energy_and_gradient`` (what guidance's steps call): on the CPU the capsules, the
    rotation (Gram-Schmidt), the energy and the gradient back to the features are compiled
    loops (``body_kernels.guidance_energy_features``); they give the torch formulas' energy
    and autograd's gradient in the features, to float64 and float32 rounding, in each
    block of them (the joints, the 6D rotation, the translation), on the scene where every
    term is met, with a tip's direction (the hands past the wrists) moved by the gradient."""
    from model import body_kernels
    from model.guidance import energy_and_gradient
    from model.hoi import HUMAN_DIMS, ROTATION_FEATURES, TRANSLATION_FEATURES

    body = CapsuleBody()
    joints, sixd, t, scale, points, holding, grids = _two_object_scene(body, cube, dtype)
    features = torch.cat([joints.flatten(2), sixd, t], -1)
    weights = Weights(1.0, 16.0, 1.0, 4.0)

    def measured() -> tuple[torch.Tensor, torch.Tensor]:
        return energy_and_gradient(body, features, points, grids, holding, weights, scale,
                                   gap=0.0, margin=0.01, reach=0.05, whole_body=whole_body)

    got = measured()
    body_kernels.enable(False)
    try:
        want = measured()
    finally:
        body_kernels.enable(True)
    tight = dtype == torch.float64
    torch.testing.assert_close(got[0], want[0], rtol=1e-9 if tight else 1e-4, atol=0)
    assert float(want[0].min()) > 0
    for name, block in (("joints", slice(0, HUMAN_DIMS)), ("rotation", ROTATION_FEATURES),
                        ("translation", TRANSLATION_FEATURES)):
        a, b = got[1][..., block], want[1][..., block]
        scale_of = float(b.abs().max())
        assert scale_of > 0, name  # each block's gradient is measured, not zero
        torch.testing.assert_close(a, b, rtol=0, atol=(1e-9 if tight else 2e-4) * scale_of,
                                   msg=lambda m, name=name: f"{name}: {m}")
    # The elbows reach the hands' tips only through their direction: their gradient is met.
    elbows = [3 * JOINT[n] + i for n in ("l_elbow", "r_elbow") for i in range(3)]
    assert float(want[1][..., elbows].abs().max()) > 0


def _walk(step: float, height: float) -> tuple[torch.Tensor, Motion]:
    """A still body, 3 frames, its left foot at ``height`` sliding ``step`` (m) along x each
    frame; the joints a leaf to differentiate."""
    j = _still(3)
    foot = JOINT["l_foot"]
    j[0, :, foot, 2] = height
    j[0, :, foot, 0] += step * torch.arange(3.0)
    j.requires_grad_(True)
    return j, Motion(j, torch.eye(3).expand(1, 3, 3, 3), torch.full((1, 3, 3), 5.0))


def test_the_nearest_hand_object_pair_is_the_first_least_of_all_pairs():
    """``_nearest_pair`` gives what the minimum over all M x P pairs gives, value and flat
    index, ties going to the first pair in that order: on random distances and on
    distances with the least repeated across hands and points."""
    g = torch.Generator().manual_seed(0)
    d = torch.rand(3, 7, 84, 64, generator=g)
    ties = torch.randint(0, 4, (3, 7, 84, 64), generator=g).float()  # many least pairs
    for case in (d, ties):
        value, index = _nearest_pair(case)
        want_value, want_index = case.flatten(-2).min(-1)
        assert torch.equal(value, want_value) and torch.equal(index, want_index)
    assert (ties.flatten(-2) == 0).sum(-1).min() > 1  # the tie case does have ties


def test_the_compiled_nearest_pair_is_the_least_of_all_pairs():
    """``body_kernels.nearest_pair`` (what ``_hand_gap`` uses where no gradient is asked
    for) gives the least distance over all hand x object point pairs and that pair's flat
    index, against the direct float64 distances; on a grid with repeated distances, the
    first pair of several as near."""
    from model import body_kernels

    g = torch.Generator().manual_seed(1)
    hands, points = torch.rand(3, 5, 84, 3, generator=g), torch.rand(3, 5, 64, 3, generator=g)
    d = (hands.double()[..., :, None, :] - points.double()[..., None, :, :]).norm(dim=-1)
    value, index = body_kernels.nearest_pair(hands, points)
    want_value, want_index = d.flatten(-2).min(-1)
    torch.testing.assert_close(value.double(), want_value, atol=1e-6, rtol=0)
    assert torch.equal(index, want_index)
    grid = torch.arange(4.0)[:, None].expand(4, 3)[None]  # points at 0, 1, 2, 3 on a line
    value, index = body_kernels.nearest_pair(grid + 0.5, grid)  # each 0.5 from two points
    assert float(value) == pytest.approx(0.5 * 3 ** 0.5) and int(index) == 0


def test_skating_energy_counts_a_planted_foot_sliding_past_the_threshold_only():
    fast = SKATE_SPEED / FPS + 0.02  # 2 cm a frame over the threshold
    j, m = _walk(fast, height=0.03)
    e = skating_energy(m)
    # Two frame steps of the left foot, each 2 cm beyond; the right foot still: the mean
    # over 2 steps x 2 feet of 0.02^2.
    assert torch.allclose(e, torch.tensor([0.02 ** 2 / 2]), rtol=1e-4)
    (g,) = torch.autograd.grad(e.sum(), j)
    foot = JOINT["l_foot"]
    # Descent pulls the last frame back and the first forwards: the slide shrinks.
    assert -g[0, 2, foot, 0] < 0 and -g[0, 0, foot, 0] > 0
    assert (g[..., 2] == 0).all()  # only across the ground
    assert g[0, :, [k for k in range(j.shape[2]) if k != foot]].abs().max() == 0
    assert skating_energy(_walk(fast, height=0.2)[1]).item() == 0  # in the air: free
    assert skating_energy(_walk(0.5 * SKATE_SPEED / FPS, 0.03)[1]).item() == 0  # slow: free


def test_the_skating_term_enters_the_energy_by_its_weight(cube):
    _, m = _walk(SKATE_SPEED / FPS + 0.02, height=0.03)
    alone = energy(BODY, m, _cube_points(), cube, torch.zeros(1), _only(skating=3.0))
    assert torch.allclose(alone, 3.0 * skating_energy(m))
    assert energy(BODY, m, _cube_points(), cube, torch.zeros(1), _only()).item() == 0


def _window(penetrating: bool):
    """A canonical-ish window: a still person, the cube in front of the chest (inside it when
    ``penetrating``), as normalised features with their normaliser."""
    j = _still(PAST + FUTURE)
    c = BODY.capsules(j)
    chest = 0.5 * (c.a[0, 0, BONE["chest"]] + c.b[0, 0, BONE["chest"]])
    centre = chest + torch.tensor([HALF + 0.05 if penetrating else 0.6, 0.0, 0.0])
    m = Motion(j, torch.eye(3).expand(1, PAST + FUTURE, 3, 3),
               centre.expand(1, PAST + FUTURE, 3).clone())
    feats = m.to_features()
    norm = Normalizer(feats.reshape(-1, FEATURE_DIMS).mean(0), torch.ones(FEATURE_DIMS))
    return m, norm, norm.normalize(feats)


def test_guidance_lowers_its_energy_and_keeps_the_past(cube):
    m, norm, x0 = _window(penetrating=True)
    steps = frozenset({0})
    hook = GuidanceHook(norm, m.frame_slice(0, PAST), _cube_points(), cube, steps,
                        _settings(_only(object_into_body=1.0)), body=BODY)
    out = hook(x0, sampling.StepInfo(0, 0, 1000))
    assert out.applied and hook.applied == [0]
    assert torch.equal(out.x0[:, :PAST], x0[:, :PAST])  # the past, bit for bit
    before = Motion.from_features(norm.denormalize(x0)[:, PAST:])
    after = Motion.from_features(norm.denormalize(out.x0)[:, PAST:])
    w = _only(object_into_body=1.0)
    e0 = energy(BODY, before, _cube_points(), cube, torch.zeros(1), w)
    e1 = energy(BODY, after, _cube_points(), cube, torch.zeros(1), w)
    assert e1 < 0.5 * e0
    # Not a scheduled step: untouched.
    skipped = hook(x0, sampling.StepInfo(1, 20, 1000))
    assert not skipped.applied and skipped.x0 is x0


def test_the_last_step_is_guided_whole_even_where_a_one_step_schedule_ends_noisy(cube):
    """The fade with noise spares the early steps; the last step's estimate is the forecast,
    so it takes the whole step, as at t = 0, even at a one-step schedule's t = T - 1; an
    earlier step at that noise level takes almost none of it."""
    m, norm, x0 = _window(penetrating=True)
    config = _settings(_only(object_into_body=1.0))

    def guided(info: sampling.StepInfo) -> torch.Tensor:
        hook = GuidanceHook(norm, m.frame_slice(0, PAST), _cube_points(), cube,
                            frozenset({info.index}), config, body=BODY)
        return hook(x0, info).x0

    at_zero = guided(sampling.StepInfo(0, 0, 1000))
    assert torch.equal(guided(sampling.StepInfo(0, 999, 1000)), at_zero)
    early = guided(sampling.StepInfo(1, 999, 1000))
    assert (early - x0).abs().max() < 0.01 * (at_zero - x0).abs().max()


def test_zero_weights_are_no_guidance_bit_for_bit(cube):
    m, norm, x0 = _window(penetrating=True)
    zero = GuidanceHook(norm, m.frame_slice(0, PAST), _cube_points(), cube, frozenset({0}),
                        _settings(Weights(0.0, 0.0, 0.0, 0.0)), body=BODY)
    out = zero(x0, sampling.StepInfo(0, 0, 1000))
    assert not out.applied and out.x0 is x0
    torch.manual_seed(0)
    net = InteractionDenoiser(CONFIGS["tiny"]).eval()
    cond = Condition(x0[:, :PAST], _cube_points()[:, :64])
    sched = respace(cosine(), 10)
    hook = GuidanceHook(norm, m.frame_slice(0, PAST), _cube_points(), cube,
                        frozenset(range(10)), _settings(Weights(0.0, 0.0, 0.0, 0.0)),
                        body=BODY)
    with torch.no_grad():
        a = sampling.sample(net, sched, cond, x0.shape, torch.Generator().manual_seed(2),
                            x0_hook=hook)
        b = sampling.sample(net, sched, cond, x0.shape, torch.Generator().manual_seed(2))
    assert torch.equal(a.x0, b.x0) and a.hook_steps == []


def test_floor_lift_puts_a_sunken_body_on_the_floor_and_leaves_one_above_it(cube):
    j = _still(4)
    below = float(ground_penetration(BODY, Motion(j, torch.eye(3).expand(1, 4, 3, 3),
                                                  torch.zeros(1, 4, 3))).max())
    j[..., 2] += below + 0.01  # stands 1 cm above the floor
    sunk = j.clone()
    sunk[:, 1:3, :, 2] -= 0.07  # frames 1 and 2 sink 6 cm below it
    far = torch.tensor([5.0, 5.0, 0.5]).expand(1, 4, 3).clone()  # nobody touches it
    m = Motion(sunk, torch.eye(3).expand(1, 4, 3, 3), far)
    out = floor_lift(BODY, m, _cube_points()[0], None)
    assert float(ground_penetration(BODY, out).max()) < 1e-6
    lifted = out.joints[..., 2] - sunk[..., 2]  # (1, 4, 22): the whole body, by one amount
    assert torch.allclose(lifted, lifted[..., :1].expand_as(lifted))
    assert torch.equal(out.joints[:, [0, 3]], sunk[:, [0, 3]])  # frames above: untouched
    assert torch.allclose(lifted[0, 1:3], torch.full((2, 22), 0.06), atol=1e-5)
    assert torch.equal(out.object_translation, far)  # an untouched object stays
    held = floor_lift(BODY, m, _cube_points()[0], None, hold=True)
    up = held.joints[0, :, 0, 2] - sunk[0, :, 0, 2]
    # Once lifted, the body stays lifted: frame 3 (above the floor) keeps frame 2's lift.
    assert float(up[0]) == 0 and torch.allclose(up[1:], torch.full((3,), 0.06), atol=1e-5)


def test_floor_lift_carries_the_held_object_with_the_body(cube):
    j = _still(2)
    j[..., 2] -= 0.05
    hand = BODY.capsules(j).b[0, 0, BONE["l_hand"]]
    centre = hand + torch.tensor([0.0, HALF + 0.005, 0.0])  # the cube's face at the hand
    m = Motion(j, torch.eye(3).expand(1, 2, 3, 3), centre.expand(1, 2, 3).clone())
    out = floor_lift(BODY, m, _cube_points()[0], None)
    up = out.joints[0, :, 0, 2] - j[0, :, 0, 2]
    assert (up > 0.04).all()
    assert torch.allclose(out.object_translation[0, :, 2] - m.object_translation[0, :, 2], up)


def test_guidance_config_reads_its_words_back_and_picks_its_steps(cube):
    c = GuidanceConfig.parse("contact=2 max_t=100 iterations=1 floor=1")
    assert c.weights.contact == 2 and c.max_t == 100 and c.iterations == 1 and c.floor
    assert GuidanceConfig.parse(c.spec()) == c and GuidanceConfig().spec() == ""
    assert GuidanceConfig.parse(c.spec(full=True)) == c
    assert GuidanceConfig.parse("") == GuidanceConfig()  # words change the default, only them
    assert GuidanceConfig.parse("ground=3").weights == dataclasses.replace(
        GuidanceConfig().weights, ground=3.0)
    assert len(GuidanceConfig().spec(full=True).split()) == 18
    pushed = GuidanceConfig.parse("margin=0.01 rate=2")
    assert (pushed.margin, pushed.rate) == (0.01, 2.0) and GuidanceConfig.parse(
        pushed.spec()) == pushed
    with pytest.raises(ValueError):
        GuidanceConfig.parse("stiffness=3")
    for wrong in ("points=0", "whole_body=2", "margin=-0.01", "rate=0", "floor=4", "push=-1",
                  "carry=2", "settle=-1", "settle_points=0"):
        with pytest.raises(ValueError, match=wrong.split("=")[0]):
            GuidanceConfig.parse(wrong)
    m, norm, _ = _window(penetrating=True)
    sched = respace(cosine(), 50)
    full = GuidanceMode(cube, GuidanceConfig.parse("max_t=500")).hook(
        norm, m.frame_slice(0, PAST), _cube_points(), sched)
    late = GuidanceMode(cube, c).hook(norm, m.frame_slice(0, PAST), _cube_points(), sched)
    assert full.steps == scheduled_steps(sched) and late.steps < full.steps
    nearest = {int((sched.timesteps - t).abs().argmin()) for t in (0, 50, 100)}
    assert late.steps == nearest  # the corrector's noise levels up to t = 100
    assert late.config == c  # the hook guides with the mode's settings


def test_the_floor_lift_acts_at_the_last_guided_step_only(cube):
    m, norm, _ = _window(penetrating=False)
    sunk = m.joints.clone()
    sunk[..., 2] -= 0.1
    m = Motion(sunk, m.object_rotation, m.object_translation)
    x0 = norm.normalize(m.to_features())
    hook = GuidanceHook(norm, m.frame_slice(0, PAST), _cube_points(), cube, frozenset({0, 3}),
                        _settings(_only(), floor=1), body=BODY)
    assert not hook(x0, sampling.StepInfo(3, 150, 1000)).applied  # not the last step
    out = hook(x0, sampling.StepInfo(0, 0, 1000))
    assert out.applied and torch.equal(out.x0[:, :PAST], x0[:, :PAST])
    after = Motion.from_features(norm.denormalize(out.x0)[:, PAST:])
    assert float(ground_penetration(BODY, after).max()) < 1e-5


def test_guidance_of_several_requests_at_once_equals_each_alone(cube):
    """Two requests (other objects, other pasts, other steps) guided by one ``guide_many``
    give each the result its hook alone gives."""
    ball = sdf_grid(ObjectAsset.from_mesh(trimesh.creation.icosphere(radius=0.15)), 40)
    m1, norm, x1 = _window(penetrating=True)
    m2, _, x2 = _window(penetrating=True)
    x2 = torch.cat([x2, x2 + 0.01 * torch.randn(x2.shape, generator=torch.Generator()
                                                .manual_seed(1))])  # two samples
    pts2 = _cube_points().expand(2, -1, -1) * 0.7

    def hooks():
        a = GuidanceHook(norm, m1.frame_slice(0, PAST), _cube_points(), cube,
                         frozenset({0, 3}), _settings(floor=1), body=BODY)
        b = GuidanceHook(norm, m2.frame_slice(0, PAST).repeat(2), pts2, ball,
                         frozenset({0, 3}), _settings(floor=1), body=BODY)
        return a, b

    info_a, info_b = sampling.StepInfo(3, 150, 1000), sampling.StepInfo(0, 0, 1000)
    a, b = hooks()
    alone = [a(x1, info_a), b(x2, info_b)]
    a, b = hooks()
    together = guide_many([(a, x1, info_a), (b, x2, info_b)])
    for one, both in zip(alone, together, strict=True):
        assert one.applied and both.applied
        torch.testing.assert_close(both.x0, one.x0, rtol=0, atol=1e-6)
    assert a.applied == [150] and b.applied == [0]


def test_the_hooks_of_two_windows_guide_together(cube):
    """Hooks of the same settings share a batch key, so that concurrent windows (other
    pasts, other objects) guide as one ``guide_many`` (``sampling.apply_hooks`` groups by
    it), and other settings do not; the key reads the body's config, not which body object
    (each window's hook holds the default body, built once, but may hold one of its own)."""
    ball = sdf_grid(ObjectAsset.from_mesh(trimesh.creation.icosphere(radius=0.15)), 40)
    m1, norm, _ = _window(penetrating=True)
    m2, _, _ = _window(penetrating=False)
    schedule = respace(cosine(1000), 50)
    a = GuidanceMode(cube).hook(norm, m1.frame_slice(0, PAST), _cube_points(), schedule)
    b = GuidanceMode(ball).hook(norm, m2.frame_slice(0, PAST), _cube_points() * 0.7, schedule)
    other = GuidanceMode(cube, _settings()).hook(norm, m1.frame_slice(0, PAST),
                                                 _cube_points(), schedule)
    assert a.body is b.body  # the default body, not one built per window
    own = dataclasses.replace(a, body=CapsuleBody())
    assert own.body is not a.body and own.batch_key() == a.batch_key()
    assert a.batch_key() == b.batch_key() != other.batch_key()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_compiled_floor_clamp_is_the_torch_formulas(dtype):
    """``floor_clamp`` on the CPU without gradient runs one loop
    (``body_kernels.floor_heights``): the torch formulas' heights to float rounding, on
    bodies of two sizes sunk so that joints and the end segments' tips (the hands, the skull)
    lie below the floor; a body above it is returned as it is."""
    from model import body_kernels

    body = CapsuleBody()
    j = torch.cat([_still(4), _still(4)]).to(dtype)
    g = torch.Generator().manual_seed(4)
    j = j + 0.1 * torch.randn(j.shape, generator=g).to(dtype)
    j[..., 2] -= torch.linspace(0.0, 1.7, 4, dtype=dtype)[:, None]  # frame 3 head down
    scale = torch.tensor([1.0, 0.8], dtype=dtype)
    m = Motion(j, torch.eye(3, dtype=dtype).expand(2, 4, 3, 3), torch.zeros(2, 4, 3, dtype=dtype))
    got = floor_clamp(body, m, scale)
    body_kernels.enable(False)
    try:
        want = floor_clamp(body, m, scale)
        high = Motion(j + torch.tensor([0.0, 0.0, 3.0], dtype=dtype), m.object_rotation,
                      m.object_translation)
        assert floor_clamp(body, high, scale) is high
    finally:
        body_kernels.enable(True)
    torch.testing.assert_close(got.joints, want.joints, rtol=0,
                               atol=1e-6 if dtype == torch.float32 else 1e-12)
    raised = want.joints[..., 2] - j[..., 2]
    tips = [JOINT[n] for n in ("l_wrist", "r_wrist", "head")]
    assert (raised > 0).any() and (raised == 0).any() and (raised[..., tips] > 0).any()
    assert floor_clamp(body, high, scale) is high


def test_floor_clamp_raises_only_the_sunken_joints_and_moves_each_towards_the_truth():
    truth = _still(3)
    truth[..., 2] += float(ground_penetration(BODY, Motion(
        truth, torch.eye(3).expand(1, 3, 3, 3), torch.zeros(1, 3, 3))).max()) + 0.01
    noise = 0.15 * torch.randn(truth.shape, generator=torch.Generator().manual_seed(3))
    guess = truth + noise
    guess[..., 2] -= 0.1  # a guess that sinks: some joints below their floor height
    m = Motion(guess, torch.eye(3).expand(1, 3, 3, 3), torch.zeros(1, 3, 3))
    out = floor_clamp(BODY, m, torch.ones(1))
    height = BODY.joint_floor(torch.ones(1))[:, None]  # (1, 1, J)
    low = guess[..., 2] < height
    assert low.any() and (~low).any()
    assert torch.equal(out.joints[~low], guess[~low])  # joints above their height: as they were
    assert torch.allclose(out.joints[..., 2][low], height.expand_as(low)[low])
    assert torch.equal(out.joints[..., :2], guess[..., :2])  # only raised
    # A projection onto a set the true joints lie in: no joint ends farther from the truth.
    before = (guess - truth).norm(dim=-1)
    after = (out.joints - truth).norm(dim=-1)
    assert (after <= before + 1e-7).all() and (after < before).any()
    assert float(ground_penetration(BODY, out).max()) < 1e-6


def test_floor_clamp_raises_a_hand_that_points_into_the_floor():
    j = _still(1)
    j[..., 2] += 0.3  # standing well above the floor ...
    wrist, elbow = JOINT["l_wrist"], JOINT["l_elbow"]
    j[0, 0, elbow] = torch.tensor([0.3, 0.3, 0.3])  # ... but the left arm reaching down:
    j[0, 0, wrist] = torch.tensor([0.3, 0.3, 0.06])  # the wrist above its floor height,
    m = Motion(j, torch.eye(3).expand(1, 1, 3, 3), torch.zeros(1, 1, 3))  # the hand's tip not
    assert float(ground_penetration(BODY, m).max()) > 0.05
    out = floor_clamp(BODY, m, torch.ones(1))
    assert float(ground_penetration(BODY, out).max()) < 1e-6
    assert float(out.joints[0, 0, wrist, 2]) > 0.06
    others = [k for k in range(22) if k != wrist]
    assert torch.equal(out.joints[0, 0, others], j[0, 0, others])


def test_the_guidance_setting_is_read_at_start_up():
    from pydantic import ValidationError

    from service.settings import Settings

    assert GuidanceConfig.parse(Settings(guidance="contact=2 floor=0").guidance) == \
        GuidanceConfig.parse("contact=2 floor=0")
    for bad in ("stiffness=2", "contact", "max_t=soon"):
        with pytest.raises(ValidationError, match="guidance"):
            Settings(guidance=bad)


def test_the_contact_gap_is_how_near_the_held_object_is_pulled(cube):
    j = _still(3)
    hand = BODY.capsules(j).b[0, 0, BONE["l_hand"]]
    centre = hand + torch.tensor([0.0, 0.08 + HALF, 0.0])  # the cube a few cm off the hand
    _, m = _at(j, centre)
    hands = BODY.surface_grid(j, only=GUIDED_CAPSULES[:2])
    near = float(marker_object_distance(hands, object_points_world(m, _cube_points()))
                 .amin().detach())  # the hands' nearest surface point to the cube's points
    w = _only(contact=1.0)
    loose = energy(BODY, m, _cube_points(), cube, torch.ones(1), w, gap=near + 0.005).detach()
    tight = energy(BODY, m, _cube_points(), cube, torch.ones(1), w, gap=near - 0.005).detach()
    assert 0.02 < near < 0.2 and float(loose) == 0
    assert float(tight) == pytest.approx(0.005 ** 2, rel=0.2)  # the frames' mean gap^2


def test_the_margin_keeps_pushing_until_the_object_is_that_far_out_of_the_body(cube):
    j = _still(3)
    c = BODY.capsules(j)
    chest = 0.5 * (c.a[0, 0, BONE["chest"]] + c.b[0, 0, BONE["chest"]])
    front = chest + torch.tensor([float(c.r[0, 0, BONE["chest"]]), 0.0, 0.0])  # its surface
    w = _only(object_into_body=1.0)
    one = torch.zeros(1, 1, 3)  # a single object point, at the cube's origin

    def at(gap: float, margin: float) -> tuple[float, torch.Tensor]:
        t, m = _at(j, front + torch.tensor([gap, 0.0, 0.0]))
        e = energy(BODY, m, one, cube, torch.zeros(1), w, margin=margin).sum()
        (g,) = torch.autograd.grad(e, t)
        return float(e.detach()), g

    assert at(0.004, 0.0)[0] == 0  # 4 mm out of the chest: nothing to lower without a margin
    e, g = at(0.004, 0.01)
    assert e == pytest.approx(0.006 ** 2, rel=0.05)  # 6 mm short of the 1 cm margin
    assert (-g[0, :, 0] > 0).all()  # pushed forwards, further out
    assert at(0.012, 0.01)[0] == 0  # beyond the margin: nothing


def test_reach_pulls_only_the_frames_whose_hand_the_forecast_brings_near(cube):
    j = _still(3)
    c = BODY.capsules(j)
    hand, r = c.b[0, 0, BONE["l_hand"]], float(c.r[0, 0, BONE["l_hand"]])
    hands = BODY.surface_grid(j, only=GUIDED_CAPSULES[:2])
    # The cube's face 4 cm beyond the hand's tip in frame 0, 30 cm in frames 1 and 2.
    offsets = torch.tensor([[0.0, 0.04, 0.0], [0.0, 0.3, 0.0], [0.0, 0.3, 0.0]])
    centres = hand + torch.tensor([0.0, HALF + r, 0.0]) + offsets
    t = centres[None].clone().requires_grad_(True)
    m = Motion(j, torch.eye(3).expand(1, 3, 3, 3), t)
    near = marker_object_distance(hands, object_points_world(m, _cube_points())).amin(-1)[0]
    assert float(near[0].detach()) < 0.05 < 0.2 < float(near[1].detach())
    w, free = _only(contact=1.0), torch.zeros(1)  # the past does not end holding it
    assert float(energy(BODY, m, _cube_points(), cube, free, w, gap=0.0).detach()) == 0
    e = energy(BODY, m, _cube_points(), cube, free, w, gap=0.0, reach=0.05).sum()
    (g,) = torch.autograd.grad(e, t)
    assert float(e.detach()) == pytest.approx(float(near[0].detach()) ** 2 / 3, rel=1e-4)
    assert torch.dot(-g[0, 0], hand - centres[0]) > 0  # frame 0 pulled to the hand
    assert (g[0, 1:] == 0).all()  # the far frames are left alone


def test_whole_body_keeps_a_leg_out_of_the_object_where_the_arms_term_sees_nothing(cube):
    j = _still(3)
    c = BODY.capsules(j)
    shin = 0.5 * (c.a[0, 0, BONE["l_shank"]] + c.b[0, 0, BONE["l_shank"]])
    centre = shin + torch.tensor([HALF, 0.0, 0.0])  # its back face through the left shin
    t, m = _at(j, centre)
    w, free = _only(body_into_object=1.0), torch.zeros(1)
    arms = energy(BODY, m, _cube_points(), cube, free, w)
    assert float(arms.detach()) == 0  # no hand or forearm point is inside the cube
    e = energy(BODY, m, _cube_points(), cube, free, w, whole_body=True).sum()
    (g,) = torch.autograd.grad(e, t)
    assert float(e.detach()) > 0 and -g[0, 0, 0] > 0  # the cube pushed forwards, off the shin


def test_push_out_carries_the_object_out_of_the_chest_to_the_margin_and_moves_nothing_else():
    j = _still(3)
    c = BODY.capsules(j)
    chest = 0.5 * (c.a[0, 0, BONE["chest"]] + c.b[0, 0, BONE["chest"]])
    # A 10 cm cube (small enough to meet only the chest): in frames 0 and 1 its back face 3
    # and 6 cm deep in the chest, in frame 2 clear of it.
    half = 0.05
    points = torch.from_numpy(procedural.box_points((2 * half,) * 3, count=200))[None]
    centres = chest + torch.tensor([[half + r, 0.0, 0.0] for r in (0.0, 0.0, 0.3)])
    centres[:2, 0] += float(c.r[0, 0, BONE["chest"]]) - torch.tensor([0.03, 0.06])
    m = Motion(j, torch.eye(3).expand(1, 3, 3, 3), centres[None].clone())
    before = BODY.signed_distance(j, object_points_world(m, points)).amin(-1)[0]
    assert float(before[0]) == pytest.approx(-0.03, abs=2e-3)
    assert float(before[1]) == pytest.approx(-0.06, abs=2e-3) and float(before[2]) > 0.05
    out = push_out(BODY, m, points, margin=0.01, iterations=4)
    after = BODY.signed_distance(j, object_points_world(out, points)).amin(-1)[0]
    # Out of the body, near the margin (each step moves by the active points' mean shortfall,
    # so it reaches the margin from below).
    assert (after[:2] > 0.007).all() and (after[:2] < 0.013).all()
    step = out.object_translation - m.object_translation
    # Forwards, mostly: the chest's capsule is short and round, so its top cap, met by the
    # cube's upper edge, also pushes a little up.
    assert (step[0, :2, 0] > 0.035).all()
    assert (step[0, :2, 1:].abs() < 0.6 * step[0, :2, :1]).all()
    assert torch.equal(out.object_translation[:, 2], m.object_translation[:, 2])
    assert out.joints is m.joints and out.object_rotation is m.object_rotation
    clear = Motion(j, m.object_rotation, m.object_translation[:, 2:].expand(1, 3, 3))
    assert push_out(BODY, clear, points, margin=0.01) is clear  # nothing inside: itself




@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_compiled_push_out_is_the_torch_steps(dtype):
    """The compiled loop (``body_kernels.push_out``) takes the torch code's steps: a walk
    with a turning 20 cm box placed through the chest, between the hands, at a hand within
    the margin, on a shin and far off, frame by frame, over two rows of one batch."""
    from model import body_kernels

    seq = procedural.untouched(frames=12)
    j = Motion.from_sequences([seq, seq]).joints.to(dtype)
    j[1] += torch.tensor([0.3, -0.2, 0.0], dtype=dtype)
    c = BODY.capsules(j)
    g = torch.Generator().manual_seed(4)
    points = torch.from_numpy(procedural.box_points((0.2, 0.2, 0.2), count=64)).to(dtype)
    points = torch.stack([points, 0.7 * points])  # (2, P, 3): one object per row
    chest = 0.5 * (c.a[..., BONE["chest"], :] + c.b[..., BONE["chest"], :])
    hands = 0.5 * (c.b[..., BONE["l_hand"], :] + c.b[..., BONE["r_hand"], :])
    shin = c.a[..., BONE["l_shank"], :]
    places = [chest + torch.tensor([0.12, 0.0, 0.0], dtype=dtype), hands,
              c.b[..., BONE["l_hand"], :] + torch.tensor([0.0, 0.0, 0.105], dtype=dtype),
              shin, chest + 5.0]
    trans = torch.stack([places[f % 5][:, f] for f in range(12)], 1)  # (2, 12, 3)
    yaw = torch.rand(2, 12, generator=g, dtype=dtype) * 6.0
    rot = rotations.rot_z(yaw)
    m = Motion(j, rot, trans)
    assert body_kernels.applies(j, rot, trans, points)
    fast = push_out(BODY, m, points, margin=0.01, iterations=3)
    body_kernels.enable(False)
    try:
        slow = push_out(BODY, m, points, margin=0.01, iterations=3)
    finally:
        body_kernels.enable(True)
    moved = (slow.object_translation - trans).norm(dim=-1)
    assert (moved[:, 4::5] == 0).all() and (moved > 0.01).sum() >= 12  # far off: not moved
    atol = 2e-5 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(fast.object_translation, slow.object_translation, atol=atol,
                               rtol=0)
    assert fast.joints is m.joints and fast.object_rotation is m.object_rotation
    clear = Motion(j, rot, chest + 5.0)
    assert push_out(BODY, clear, points, margin=0.01) is clear  # nothing near: itself

def test_carried_hands_move_with_the_pushed_object_and_keep_their_hold():
    """A 10 cm cube on the left hand's fingertips, pushed 6 cm along the hand in frame 0 (as
    ``push_out`` would move it) and not in frame 1: ``carry_hands`` moves the left wrist by
    the push where the object moved, so the hand stays on the object; the right wrist, away
    from it, and every other joint stay."""
    j = _still(2)
    c = BODY.capsules(j)
    hand = BONE["l_hand"]
    half = 0.05
    points = torch.from_numpy(procedural.box_points((2 * half,) * 3, count=200))[None]
    tip = c.b[0, :, hand]  # the left hand's tip in each frame
    axis = (c.b[0, 0, hand] - c.a[0, 0, hand]) / (c.b[0, 0, hand] - c.a[0, 0, hand]).norm()
    centre = tip + (half + float(c.r[0, 0, hand])) * axis  # the cube just past the fingertips
    before = Motion(j, torch.eye(3).expand(1, 2, 3, 3), centre[None].clone())
    push = torch.stack([0.06 * axis, torch.zeros(3)])[None]  # push_out's, in frame 0
    after = Motion(j, before.object_rotation, before.object_translation + push)
    out = carry_hands(BODY, before, after, points)
    moved = out.joints - j
    wrist = JOINT["l_wrist"]
    torch.testing.assert_close(moved[0, 0, wrist], push[0, 0])
    assert float(moved.abs().sum()) == pytest.approx(float(push[0, 0].abs().sum()), rel=1e-6)
    held = marker_object_distance(BODY.surface_grid(out.joints, only=GUIDED_CAPSULES[:1]),
                                  object_points_world(out, points)).amin(-1)
    left = marker_object_distance(BODY.surface_grid(j, only=GUIDED_CAPSULES[:1]),
                                  object_points_world(after, points)).amin(-1)
    assert float(held[0, 0]) < 0.01 and float(left[0, 0]) > 0.04  # kept hold; without, lost
    assert carry_hands(BODY, before, before, points) is before  # no move: itself


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_compiled_hand_surface_test_is_the_grid_s_least_distance(dtype):
    """``body_kernels.surface_within`` (what ``hands_touching``, and so the carry and the
    floor lift, use on the CPU) says, for each hand, whether the least distance from the
    points of its capsule's surface grid to the posed object's points, measured directly in
    float64, is below each threshold; some frames are and some are not (the far one never);
    ``hands_touching`` the same with the loops and the torch formulas."""
    from model import body_kernels
    from model.body import RING_TABLE
    from model.guidance import hands_touching

    body = CapsuleBody()
    j, centres = _six_frame_scene(body)
    g = torch.Generator().manual_seed(2)
    rot = rotations.sixd_to_matrix(
        rotations.matrix_to_6d(torch.eye(3, dtype=torch.float64).expand(2, 6, 3, 3))
        + 0.3 * torch.randn(2, 6, 6, generator=g, dtype=torch.float64))
    m = Motion(j, rot, centres.expand(2, -1, -1).clone())
    small = torch.from_numpy(procedural.box_points((0.1, 0.1, 0.1), count=64)).double()[None]
    points = torch.cat([_cube_points().double()[:, :64], small])  # each row its own object
    grid = body.surface_grid(m.joints, only=GUIDED_CAPSULES[:2])  # (2, 6, 2S, 3)
    direct = (grid[..., :, None, :] - object_points_world(m, points)[..., None, :, :]
              ).norm(dim=-1).amin(-1).unflatten(-1, (2, -1)).amin(-1)  # (2, 6, 2)
    c = body.capsules(m.joints.to(dtype))
    # Thresholds between the measured distances (none within float32 rounding of one).
    levels = direct.flatten().sort().values
    between = [float(x) for x in 0.5 * (levels[1:] + levels[:-1])
               if float(x) < 1.0 and float((levels - x).abs().min()) > 1e-5]
    assert len(between) >= 10
    for distance in between:
        got = body_kernels.surface_within(
            c.a, c.b, c.r, m.object_rotation.to(dtype), m.object_translation.to(dtype),
            points.to(dtype), GUIDED_CAPSULES[:2], RING_TABLE, distance)
        assert got.dtype == torch.bool and got.shape == (2, 6, 2)
        assert torch.equal(got, direct < distance), distance
    assert (direct < CONTACT).any() and (direct >= CONTACT).any() and (direct[:, 5] > 1).all()
    low = Motion(*(x.to(dtype) for x in (m.joints, m.object_rotation, m.object_translation)))
    compiled = hands_touching(body, low, points.to(dtype))
    body_kernels.enable(False)
    try:
        formulas = hands_touching(body, low, points.to(dtype))
    finally:
        body_kernels.enable(True)
    assert torch.equal(compiled, formulas) and torch.equal(compiled, direct < CONTACT)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_compiled_hand_state_is_the_torch_formulas(dtype):
    """``CapsuleBody.hand_state`` (guidance's past state on the CPU: the body's size and
    whether a hand marker of the past's last frame is within a distance of the object) says
    what the torch formulas measured directly in float64 say, at thresholds a tenth of a
    millimetre either side of each measured distance; on pasts ending in each frame of the
    six-frame scene (their earlier frames 3 m away), one row smaller and turned about z (so
    the body's size and the markers' heading count), the objects turned at random; some
    hold, some do not. The hook's past state is the same with the loops as with the torch
    formulas."""
    from model import body_kernels
    from model.body import HAND_MARKERS
    from model.rotations import rot_z

    body = CapsuleBody()
    j, centres = _six_frame_scene(body)  # (2, 6, 22, 3), (6, 3)
    g = torch.Generator().manual_seed(3)
    rot = rotations.sixd_to_matrix(
        rotations.matrix_to_6d(torch.eye(3, dtype=torch.float64).expand(2, 6, 3, 3))
        + 0.3 * torch.randn(2, 6, 6, generator=g, dtype=torch.float64))
    # Row 1 a smaller body (its capsules scaled), its scene shrunk with it and turned.
    turn = rot_z(torch.tensor([0.7], dtype=torch.float64))[0]
    j[1] = 0.85 * j[1] @ turn.T
    rot[1] = turn @ rot[1]
    trans = torch.stack([centres, 0.85 * centres @ turn.T])  # (2, 6, 3)
    # Row (k, b): a still past of PAST frames, frame k of row b's scene.
    joints = j.transpose(0, 1).reshape(12, 1, 22, 3).expand(-1, PAST, -1, -1).contiguous()
    joints[:, :-1, :, 0] += 3.0  # the earlier frames elsewhere: only the last one counts
    last_rot = rot.transpose(0, 1).reshape(12, 3, 3)
    last_trans = trans.transpose(0, 1).reshape(12, 3)
    small = torch.from_numpy(procedural.box_points((0.1, 0.1, 0.1), count=64)).double()[None]
    points = torch.cat([_cube_points().double()[:, :64], small]).repeat(6, 1, 1)
    body_kernels.enable(False)
    try:
        scale = body.scale(joints)
        markers = body.markers(joints[:, -1:], scale, only=list(HAND_MARKERS))  # (12, 1, M, 3)
    finally:
        body_kernels.enable(True)
    posed = object_points_world(Motion(joints[:, -1:], last_rot[:, None], last_trans[:, None]),
                                points)  # (12, 1, P, 3)
    direct = (markers[..., :, None, :] - posed[..., None, :, :]).norm(dim=-1).amin((-1, -2))[:, 0]
    # Just below and just above each row's distance: a tenth of a millimetre decides.
    between = [float(d) + e for d in direct if float(d) < 1.0 for e in (-1e-4, 1e-4)]
    assert len(between) >= 10
    low = [x.to(dtype) for x in (joints, last_rot, last_trans, points)]
    for distance in between:
        size, holding = body.hand_state(*low, distance)
        assert holding.dtype == dtype and holding.shape == (12,)
        assert torch.equal(holding == 1, direct < distance), distance
        torch.testing.assert_close(size, scale.to(dtype))
    assert (direct < CONTACT).any() and (direct >= CONTACT).any()
    past = Motion(*(x.to(dtype) for x in (joints, last_rot[:, None].expand(-1, PAST, -1, -1),
                                          last_trans[:, None].expand(-1, PAST, -1))))
    compiled = GuidanceHook(None, past, low[3], None, frozenset()).past_state()
    body_kernels.enable(False)
    try:
        formulas = GuidanceHook(None, past, low[3], None, frozenset()).past_state()
    finally:
        body_kernels.enable(True)
    assert torch.equal(compiled[1], formulas[1]) and torch.equal(compiled[1] == 1,
                                                                 direct < CONTACT)
    torch.testing.assert_close(compiled[0], formulas[0])


def test_the_push_acts_at_the_last_guided_step_on_the_future_object_only(cube):
    m, norm, x0 = _window(penetrating=True)
    hook = GuidanceHook(norm, m.frame_slice(0, PAST), _cube_points(), cube, frozenset({0, 3}),
                        _settings(_only(), push=3, margin=0.01), body=BODY)
    assert hook.due(sampling.StepInfo(0, 0, 1000)) and not hook.due(
        sampling.StepInfo(3, 150, 1000))
    out = hook(x0, sampling.StepInfo(0, 0, 1000))
    assert out.applied and torch.equal(out.x0[:, :PAST], x0[:, :PAST])
    before = Motion.from_features(norm.denormalize(x0)[:, PAST:])
    after = Motion.from_features(norm.denormalize(out.x0)[:, PAST:])
    assert torch.allclose(after.joints, before.joints, atol=1e-6)
    assert torch.allclose(after.object_rotation, before.object_rotation, atol=1e-6)
    inside = BODY.signed_distance(after.joints, object_points_world(after, _cube_points()))
    assert float(BODY.signed_distance(before.joints, object_points_world(
        before, _cube_points())).amin()) < -0.01 and float(inside.amin()) > 0  # all out
    # With ``carry``, and the left hand laid along the cube's side: the same push, and only
    # the left wrist moves, by the object's push.
    j = m.joints.clone()
    centre = m.object_translation[0, 0]
    j[:, :, JOINT["l_wrist"]] = centre + torch.tensor([0.0, HALF + 0.02, 0.0])
    j[:, :, JOINT["l_elbow"]] = centre + torch.tensor([-0.25, HALF + 0.02, 0.0])
    x1 = norm.normalize(Motion(j, m.object_rotation, m.object_translation).to_features())
    hooks = [GuidanceHook(norm, Motion(j, m.object_rotation, m.object_translation
                                       ).frame_slice(0, PAST), _cube_points(), cube,
                          frozenset({0}), _settings(_only(), push=3, margin=0.01, carry=carry),
                          body=BODY) for carry in (0, 1)]
    plain, carried = (Motion.from_features(norm.denormalize(h(x1, sampling.StepInfo(
        0, 0, 1000)).x0)[:, PAST:]) for h in hooks)
    start = Motion.from_features(norm.denormalize(x1)[:, PAST:])
    torch.testing.assert_close(carried.object_translation, plain.object_translation)
    step = plain.object_translation - start.object_translation  # (1, F, 3)
    assert float(step.norm(dim=-1).min()) > 0.01  # pushed in every frame
    shift = carried.joints - start.joints
    torch.testing.assert_close(shift[:, :, JOINT["l_wrist"]], step, atol=1e-5, rtol=0)
    rest = [k for k in range(len(JOINT)) if k != JOINT["l_wrist"]]
    assert float(shift[:, :, rest].abs().max()) < 1e-6


def test_settle_pushes_a_blended_window_out_of_the_body_only_from_its_frame_on(cube):
    """``GuidanceHook.settle``: the push out of the body once more on frames the sampler did
    not see (a blend toward the direct forecast), from ``settle``'s frame of the forecast on;
    before it, or with no push, the window itself."""
    m, norm, _ = _window(penetrating=True)
    fut = m.frame_slice(PAST)
    hook = GuidanceHook(norm, m.frame_slice(0, PAST), _cube_points(), cube, frozenset({0}),
                        _settings(margin=0.01, push=3, settle=25), body=BODY)
    assert hook.settle(fut, 0) is fut  # the first window: left as it is
    out = hook.settle(fut, 25)
    depth = lambda x: BODY.signed_distance(x.joints, object_points_world(  # noqa: E731
        x, _cube_points())).amin(-1)
    assert (depth(fut) < -0.06).all() and (depth(out) > 0).all()  # 7 cm in, then out
    no_push = dataclasses.replace(hook, config=dataclasses.replace(hook.config, push=0))
    assert no_push.settle(fut, 25) is fut


def test_the_settle_pushes_with_its_own_count_of_the_objects_points(cube):
    """``GuidanceConfig.settle_points``: the settle's push sees that many of the request's
    object points, guidance's energy and push ``points``; pushed with all of them, every one
    leaves the body, pushed with only the first, not every one does."""
    m, norm, _ = _window(penetrating=True)
    past, fut, pts = m.frame_slice(0, PAST), m.frame_slice(PAST), _cube_points()  # 200 points
    sched = respace(cosine(), 50)

    def hook(settle_points: int) -> GuidanceHook:
        return GuidanceMode(cube, _settings(points=1, settle_points=settle_points, margin=0.01,
                                            push=3, settle=0)).hook(norm, past, pts, sched)

    depth = lambda x: BODY.signed_distance(x.joints, object_points_world(  # noqa: E731
        x, pts)).amin(-1)
    every, one = hook(200), hook(1)
    assert every.points.shape[1] == 1 and every.settle_points.shape[1] == 200
    assert one.settle_points is None  # the energy's own points
    every.body = one.body = BODY
    assert (depth(fut) < -0.06).all() and (depth(every.settle(fut, 0)) > 0).all()
    assert not (depth(one.settle(fut, 0)) > 0).all()
