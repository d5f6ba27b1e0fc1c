"""Gait events (Zeni et al. 2008), strides and spatio-temporal parameters on a synthetic walk whose
events are known: ``synthetic.motions.gait`` keys each leg's stride from its heel strike (phase 0
of the left leg at t = 0, 1.1, 2.2 s; the right half a stride later)."""
from __future__ import annotations

import numpy as np
import pytest

from torchmocap import names
from torchmocap.kinematics import gait_cycles, gait_events, gait_points, gait_summary, time_normalise

FPS, T, STRIDE = 60.0, 240, 1.1


@pytest.fixture(scope="module")
def walk():
    from torchmocap.body import load_repository
    from torchmocap.synthetic.motions import get_motion, ground

    m = load_repository().model(10).double()
    mo = ground(get_motion("gait", T, FPS, stride_period=STRIDE), m)
    P = m.forward_kinematics(mo.local_rotations.double(), mo.root_translation.double())
    pts = gait_points(P, m.rest_frames, m.joints, {"left": 0.2, "right": 0.2})
    t = np.arange(T) / FPS
    ev = {s: gait_events(pts[f"{s}_heel"], pts[f"{s}_toe"], pts["pelvis"], pts["forward"], t) for s in ("left", "right")}
    return m, mo, P, pts, t, ev


def test_foot_strikes_within_two_frames_of_the_known_ones(walk):
    _, _, _, _, _, ev = walk
    for side, phase in (("left", 0.0), ("right", 0.5)):
        known = np.array([(k + phase) * STRIDE * FPS for k in range(5)])
        known = known[(known > 2) & (known < T - 3)]  # an extremum at the very edge is not found
        got = ev[side]["strike"]
        assert len(got) == len(known), (side, got, known)
        assert np.abs(got - known).max() <= 2, (side, got, known)  # measured 1 frame early


def test_foot_offs_within_two_frames_of_the_foot_leaving_the_floor(walk):
    """The independent reference: the frame the foot's lowest vertex rises through 1 cm, after its
    stance (the synthetic foot also dips near the floor in mid-swing; those dips are not offs)."""
    m, _, P, _, _, ev = walk
    for side in ("left", "right"):
        f = names.SEGMENT_INDEX[f"{side}_foot"]
        sel = m.labels == f
        low = (P[:, f, 2, :3] @ m.vertices[sel].T + P[:, f, 2, 3:4]).amin(-1).numpy()
        lifts = np.nonzero((low[1:] > 0.01) & (low[:-1] <= 0.01))[0] + 1
        for off in ev[side]["off"]:
            assert np.abs(lifts - off).min() <= 2, (side, off, lifts)  # measured 2 frames late
        assert len(ev[side]["off"]) >= 3


def test_strides_and_spatiotemporal_parameters(walk):
    _, mo, _, pts, t, ev = walk
    cycles = gait_cycles(ev, t, {s: pts[f"{s}_heel"] for s in ("left", "right")}, pts["forward"])
    assert {c["side"] for c in cycles} == {"left", "right"}
    root_x = mo.root_translation[:, 0].numpy()
    for c in cycles:
        a, b = c["strike_frame"], c["next_strike_frame"]
        assert c["stride_time_s"] == pytest.approx(STRIDE, abs=1.5 / FPS)
        # the heel travels one stride while the body does: against the pelvis root's own path
        assert c["stride_length_m"] == pytest.approx(abs(root_x[b] - root_x[a]), abs=0.01)
        assert c["speed_m_s"] == pytest.approx(c["stride_length_m"] / c["stride_time_s"])
        assert 55 < c["stance_percent"] < 70  # normal walking: about 60 %
        assert c["step_length_m"] == pytest.approx(c["stride_length_m"] / 2, abs=0.05)  # a symmetric walk
    s = gait_summary(cycles)
    assert s["cadence_steps_per_min"] == pytest.approx(2 * 60 / STRIDE, rel=0.02)


def test_standing_still_has_no_events():
    t = np.arange(100) / 50.0
    still = np.zeros((100, 3))
    rng = np.random.default_rng(0)
    ev = gait_events(still + rng.normal(0, 0.002, (100, 3)), still, still + [0, 0, 1], np.tile([1.0, 0, 0], (100, 1)), t)
    assert len(ev["strike"]) == 0 and len(ev["off"]) == 0


def test_time_normalise():
    t = np.linspace(0, 2, 201)
    x = np.stack([np.sin(np.pi * t), t], 1)
    out = time_normalise(x, t, 0.5, 1.5)
    assert out.shape == (101, 2)
    np.testing.assert_allclose(out[:, 1], np.linspace(0.5, 1.5, 101), atol=1e-12)
    np.testing.assert_allclose(out[[0, 50, 100], 0], np.sin(np.pi * np.array([0.5, 1.0, 1.5])), atol=1e-3)
    x[100, 0] = np.nan
    assert np.isnan(time_normalise(x, t, 0.5, 1.5)).all()
