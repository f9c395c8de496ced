import torch

from model import body_kernels, rotations
from model.body import HAND_MARKERS, MARKER_NAMES, CapsuleBody
from model.correction import (
    CorrectionHook,
    CorrectionMode,
    Corrector,
    Frames,
    blend,
    choose_reference,
    contact_counts,
    from_reference,
    plausible,
    reference_frames,
    scheduled_steps,
    second_half_steps,
    to_reference,
)
from model.data import procedural
from model.diffusion import sampling
from model.diffusion.schedule import cosine, respace
from model.hoi import HUMAN_DIMS, PAST, Motion, canonical_frame, to_canonical
from model.nets.dct import dct, dct_matrix, idct
from model.nets.stgnn import CorrectorConfig, InteractionPredictor
from model.predictor import Normalizer
from model.training.corrector import corrector_losses

BODY = CapsuleBody()
BOX = (0.3, 0.33, 0.3)


def test_dct_identity_and_low_pass():
    x = torch.randn(4, 35, 9)
    torch.testing.assert_close(idct(dct(x, 35), 35), x, atol=1e-5, rtol=0)
    basis = dct_matrix(35)
    smooth = (torch.randn(10, 2).T @ basis[:10]).T  # (35, 2): only the first 10 frequencies
    torch.testing.assert_close(idct(dct(smooth, 10), 35), smooth, atol=1e-5, rtol=0)
    rough = basis[20][:, None]  # frequency 20 alone
    assert idct(dct(rough, 10), 35).abs().max() < 1e-5


def _canonical(seq) -> Motion:
    m = Motion.from_sequences([seq])
    return to_canonical(m, canonical_frame(m.frame_slice(0, PAST)))


def test_world_to_marker_frame_and_back_is_identity():
    m = _canonical(procedural.carry(frames=35, heading=0.5))
    f = reference_frames(m.joints, BODY)
    assert f.origin.shape == (1, 68, 35, 3)
    rot = rotations.sixd_to_matrix(torch.randn(1, 35, 6))
    trans = torch.randn(1, 35, 3)
    rr, rt = to_reference(rot, trans, f)
    back_r, back_t = from_reference(rr, rt, f)
    torch.testing.assert_close(back_r, rot[:, None].expand_as(back_r), atol=1e-5, rtol=0)
    torch.testing.assert_close(back_t, trans[:, None].expand_as(back_t), atol=1e-5, rtol=0)
    # A carried box is still in its hand's frame.
    hand = 1 + MARKER_NAMES.index("l_palm")
    _, rel = to_reference(m.object_rotation, m.object_translation, f)
    assert (rel[0, hand] - rel[0, hand, :1]).norm(dim=-1).max() < 1e-3
    # Node by node, by the definition: R_n^T rot and R_n^T (trans - o_n), R_0 = I and every
    # marker's R_n the body's heading turned about +z (here turning through two radians).
    yaw = torch.linspace(0.0, 2.0, 35)[None]
    f = Frames(torch.randn(1, 68, 35, 3), rotations.rot_z(yaw))
    rr, rt = to_reference(rot, trans, f)
    for n in (0, 1, hand, 67):
        r_n = torch.eye(3).expand(1, 35, 3, 3) if n == 0 else rotations.rot_z(yaw)
        torch.testing.assert_close(rr[:, n], r_n.transpose(-1, -2) @ rot, atol=1e-6, rtol=0)
        want = (r_n.transpose(-1, -2) @ (trans - f.origin[:, n])[..., None])[..., 0]
        torch.testing.assert_close(rt[:, n], want, atol=1e-6, rtol=0)
    # One node per row: that node's inverse.
    many = Frames(f.origin.expand(3, -1, -1, -1), f.turn.expand(3, -1, -1, -1))
    nodes = torch.tensor([0, hand, 5])
    rows = torch.arange(3)
    r3, t3 = (x.expand(3, *x.shape[1:]) for x in (rr, rt))
    one_r, one_t = from_reference(r3[rows, nodes], t3[rows, nodes], many, nodes)
    torch.testing.assert_close(one_r, rot.expand(3, -1, -1, -1), atol=1e-5, rtol=0)
    torch.testing.assert_close(one_t, trans.expand(3, -1, -1), atol=1e-5, rtol=0)


def _pts():
    return torch.from_numpy(procedural.box_points(BOX, 128))[None]


def test_reference_choice_on_hand_made_cases():
    carry = _canonical(procedural.carry(frames=35)).frame_slice(PAST)
    ref = choose_reference(contact_counts(BODY, carry, _pts()))
    assert int(ref) - 1 in HAND_MARKERS
    away = Motion(carry.joints, carry.object_rotation,
                  carry.object_translation + torch.tensor([3.0, 0.0, 0.0]))  # floating
    assert int(choose_reference(contact_counts(BODY, away, _pts()))) == 0  # the ground
    assert bool(plausible(BODY, carry, _pts()))
    assert not bool(plausible(BODY, away, _pts()))
    inside = Motion(carry.joints, carry.object_rotation, carry.joints[:, :, 3].clone())
    assert not bool(plausible(BODY, inside, _pts() * 0.5))  # through the torso


def test_blend_weights():
    a, b = torch.zeros(3), torch.ones(3)
    torch.testing.assert_close(blend(a, b, 1000, 1000), a)
    torch.testing.assert_close(blend(a, b, 0, 1000), b)
    torch.testing.assert_close(blend(a, b, 250, 1000), torch.full((3,), 0.75))


def test_schedule_maps_onto_respacings():
    full = scheduled_steps(cosine())
    assert sorted(full) == list(range(0, 501, 50))  # 11 of 1000, all in the second half
    for n in (100, 50, 20):
        s = respace(cosine(), n)
        steps = scheduled_steps(s)
        spacing = 1000 / n
        ts = sorted(int(s.timesteps[i]) for i in steps)
        assert len(steps) == 11 and max(ts) <= 500 + spacing
        for target in range(0, 501, 50):
            assert min(abs(t - target) for t in ts) <= spacing / 2 + 1
    half = second_half_steps(respace(cosine(), 50))
    assert all(int(respace(cosine(), 50).timesteps[i]) <= 500 for i in half)


def test_the_correctors_schedule_can_stop_at_a_lower_noise_level():
    from service.settings import Settings

    s = respace(cosine(), 50)
    net = InteractionPredictor(CorrectorConfig(hidden=8, blocks=1))
    m = Motion.from_sequences([procedural.carry(frames=PAST + 25)])
    norm = Normalizer(torch.zeros(m.to_features().shape[-1]),
                      torch.ones(m.to_features().shape[-1]))
    points = torch.from_numpy(procedural.box_points(BOX, count=64))[None]

    def levels(mode: CorrectionMode) -> list[int]:
        hook = mode.hook(norm, m.frame_slice(0, PAST), points, s)
        return sorted(int(s.timesteps[i]) for i in hook.steps)

    paper = levels(CorrectionMode(Corrector(net)))
    low = levels(CorrectionMode(Corrector(net), max_t=100))
    assert len(paper) == 11 and max(paper) >= 480  # up to T/2
    assert len(low) == 3 and max(low) <= 120 and set(low) <= set(paper)  # 0, 50, 100's
    assert Settings().corrector_max_t == 100 and Settings(corrector_max_t=500).corrector_max_t \
        == 500


def _hook(gate: bool, steps, relative=True):
    torch.manual_seed(0)
    m = _canonical(procedural.carry(frames=35))
    corr = Corrector(InteractionPredictor(CorrectorConfig()))
    norm = Normalizer.fit(m.to_features())
    return CorrectionHook(corr, norm, m.frame_slice(0, PAST), _pts(), steps, gate=gate,
                          relative=relative), m, norm


def test_plausible_sample_left_alone():
    hook, m, norm = _hook(True, scheduled_steps(cosine()))
    x0 = norm.normalize(m.to_features())
    out = hook(x0, sampling.StepInfo(index=0, t=0, num_train_timesteps=1000))
    assert not out.applied and out.x0 is x0 and hook.applied == []


class Fixed:
    """A denoiser that always answers the same window."""

    def __init__(self, x0):
        self.x0 = x0

    def encode(self, c):
        return None

    def decode(self, x, t, mem):
        return self.x0


def test_hook_fires_only_at_scheduled_steps():
    for n in (1000, 50, 20):
        sched = respace(cosine(), n)
        hook, m, norm = _hook(False, scheduled_steps(sched))
        out = sampling.sample(Fixed(norm.normalize(m.to_features())), sched, None,
                              (1, 35, m.to_features().shape[-1]),
                              torch.Generator().manual_seed(0), x0_hook=hook)
        expected = sorted((int(sched.timesteps[i]) for i in scheduled_steps(sched)),
                          reverse=True)
        assert out.hook_steps == expected == hook.applied
        assert hook.reference_name() in [MARKER_NAMES[i] for i in HAND_MARKERS]


def test_trained_corrector_prefers_the_hand_frame():
    torch.manual_seed(0)
    seqs = [procedural.carry(frames=35, speed=0.5 + 0.1 * k, heading=0.4 * k) for k in range(8)]
    m = to_canonical(Motion.from_sequences(seqs),
                     canonical_frame(Motion.from_sequences(seqs).frame_slice(0, PAST)))
    pts = _pts().expand(8, -1, -1)
    corr = Corrector(InteractionPredictor(CorrectorConfig(hidden=32, blocks=1, dropout=0.0)))
    opt = torch.optim.Adam(corr.net.parameters(), lr=3e-3)
    for _ in range(60):
        t = corrector_losses(corr, m, pts)
        loss = t["translation"] + t["rotation"] + t["velocity"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        rot, trans = corr.predict(m.joints, m.object_rotation[:, :PAST],
                                  m.object_translation[:, :PAST])
    truth = m.object_translation[:, PAST:]
    hand = 1 + MARKER_NAMES.index("l_palm")
    err_hand = (trans[:, hand, PAST:] - truth).norm(dim=-1).mean()
    err_ground = (trans[:, 0, PAST:] - truth).norm(dim=-1).mean()
    assert err_hand < 0.5 * err_ground, (float(err_hand), float(err_ground))


def test_batched_corrections_equal_one_by_one():
    from model.correction import correct_many

    hook_a, m, norm = _hook(False, scheduled_steps(cosine()))
    hook_b = CorrectionHook(hook_a.corrector, norm, hook_a.past, hook_a.points,
                            hook_a.steps, gate=False, relative=False)
    x_a = norm.normalize(m.to_features()) + 0.3
    x_b = norm.normalize(m.to_features()) - 0.2
    infos = (sampling.StepInfo(0, 0, 1000), sampling.StepInfo(5, 250, 1000))
    with torch.no_grad():
        together = correct_many([(hook_a, x_a, infos[0]), (hook_b, x_b, infos[1])])
        alone = [correct_many([(hook_a, x_a, infos[0])])[0],
                 correct_many([(hook_b, x_b, infos[1])])[0]]
    for t, a in zip(together, alone, strict=True):
        assert t.applied == a.applied
        torch.testing.assert_close(t.x0, a.x0, atol=1e-5, rtol=1e-5)
    assert together[0].applied and not torch.equal(together[0].x0, x_a)  # corrected
    not_due = sampling.StepInfo(1, 7, 1000)  # t = 7 is not a scheduled noise level
    skipped = correct_many([(hook_a, x_a, not_due)])[0]
    assert not skipped.applied and skipped.x0 is x_a


def test_correction_from_the_known_past_equals_the_whole_window_formula():
    """The hook computes the past's markers and the body's size once and estimates only the
    future; where the estimate's past frames are the past itself, that is the corrector run
    over the whole window (markers of every frame, the reference chosen from the future's
    contacts, the chosen node's forecast blended in)."""
    hook, m, norm = _hook(False, scheduled_steps(cosine()))
    torch.nn.init.normal_(hook.corrector.net.out.lin.weight, std=0.05)  # a non-trivial net
    g = torch.Generator().manual_seed(3)
    feats = m.to_features()
    feats[:, PAST:] += 0.01 * torch.randn(feats[:, PAST:].shape, generator=g)
    est = Motion.from_features(feats)
    info = sampling.StepInfo(max(hook.steps), 250, 1000)  # not the last step: blended at 250
    with torch.no_grad():
        out = hook(norm.normalize(feats), info)
        body = hook.corrector.body
        scale = body.scale(hook.past.joints)
        markers = body.markers(est.joints, scale)
        rot, trans = hook.corrector.predict(est.joints, hook.past.object_rotation,
                                            hook.past.object_translation, markers)
        ref = choose_reference(contact_counts(body, est.frame_slice(PAST), hook.points,
                                              markers[:, PAST:]))
        expected = feats.clone()
        expected[:, PAST:, HUMAN_DIMS:] = blend(
            feats[:, PAST:, HUMAN_DIMS:], torch.cat([rotations.matrix_to_6d(rot[0, ref[0], PAST:]),
                                             trans[0, ref[0], PAST:]], -1)[None], 250, 1000)
    assert out.applied and int(ref[0]) > 0  # a marker reference: the relative path
    torch.testing.assert_close(norm.denormalize(out.x0), expected, atol=1e-5, rtol=1e-5)


def test_traced_corrector_predicts_as_the_eager_one():
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "checkpoints" / "corrector.pt"
    eager, traced = Corrector.load(path), Corrector.load(path, traced=True)
    m = Motion.concat([_canonical(procedural.carry(frames=35, heading=0.5 * k))
                       for k in range(3)], 0)
    with torch.no_grad():
        for nodes in (None, torch.tensor([0, 5, 30])):
            a = eager.predict(m.joints, m.object_rotation[:, :PAST],
                              m.object_translation[:, :PAST], nodes=nodes)
            b = traced.predict(m.joints, m.object_rotation[:, :PAST],
                               m.object_translation[:, :PAST], nodes=nodes)
            for x, y in zip(a, b, strict=True):
                torch.testing.assert_close(y, x, atol=1e-5, rtol=1e-5)
    assert a[1].shape == (3, 35, 3)  # one node per row


def test_rows_name_the_correctors_schedule_when_it_is_not_the_papers():
    from model.tasks.evaluate import guidance_labels

    paper, low = guidance_labels(None), guidance_labels(None, corrector_max_t=100)
    assert paper["full"] == "InterDiff (full)"
    assert low["full"] == "InterDiff (full) (corrector t <= 100)" and "t <= 100" in low["both"]
    assert low["guidance"] == paper["guidance"] and low["diffusion"] == paper["diffusion"]


def test_the_correction_with_compiled_markers_is_the_torch_formulas():
    """The hook's markers by the compiled loops (``model.body_kernels``, served) or by the
    torch formulas: the same corrected window to float32 rounding, on a window whose hand is
    pushed into the torso (markers moved out of a neighbour)."""
    hook, m, norm = _hook(False, scheduled_steps(cosine()))
    torch.nn.init.normal_(hook.corrector.net.out.lin.weight, std=0.05)  # a non-trivial net
    feats = m.to_features()
    feats[:, PAST:] += 0.02 * torch.randn(feats[:, PAST:].shape,
                                          generator=torch.Generator().manual_seed(4))
    x0 = norm.normalize(feats)
    info = sampling.StepInfo(0, 250, 1000)
    out = {}
    with torch.no_grad():
        for on in (True, False):
            body_kernels.enable(on)
            try:
                out[on] = hook(x0, info)
            finally:
                body_kernels.enable(True)
    assert out[True].applied and out[False].applied
    assert not torch.equal(out[True].x0, x0)
    # Features (m, 6D rotations) to a micrometre; the markers themselves agree to 2e-6 m.
    torch.testing.assert_close(norm.denormalize(out[True].x0), norm.denormalize(out[False].x0),
                               atol=1e-5, rtol=0)


def test_the_last_step_is_corrected_whole_even_where_a_one_step_schedule_ends_noisy():
    """The blend x0 t/T + corrected (1 - t/T) spares the early steps; the last step's estimate
    is the forecast, so it takes the whole correction, as at t = 0, even at a one-step
    schedule's t = T - 1 (the served point forecast); an earlier step at that noise level
    takes a thousandth of it."""
    hook, m, norm = _hook(False, frozenset({0, 1}))
    torch.nn.init.normal_(hook.corrector.net.out.lin.weight, std=0.05)  # a non-trivial net
    x0 = norm.normalize(m.to_features())
    with torch.no_grad():
        at_zero = hook(x0, sampling.StepInfo(0, 0, 1000)).x0
        last_noisy = hook(x0, sampling.StepInfo(0, 999, 1000)).x0
        early = hook(x0, sampling.StepInfo(1, 999, 1000)).x0
    assert (at_zero - x0).abs().max() > 0.1  # the correction moves the object
    torch.testing.assert_close(last_noisy, at_zero, atol=0, rtol=0)
    torch.testing.assert_close(early - x0, 0.001 * (at_zero - x0), atol=1e-4, rtol=1e-3)
