"""The run report's plots draw the run's own numbers, with units and legends: the lower-limb angles
(3 joints x 3 planes, left against right) and one panel per joint centre."""
from __future__ import annotations

import numpy as np

from torchmocap import names
from torchmocap.kinematics import LOWER_LIMB_JOINTS
from torchmocap.report import ANGLE_AXES, plot_joint_panels, plot_lower_limb_angles


def _lines(ax) -> dict[str, np.ndarray]:
    return {ln.get_label(): np.asarray(ln.get_ydata(), dtype=float) for ln in ax.get_lines()}


def test_lower_limb_angle_panels_draw_each_side_and_plane():
    import matplotlib.pyplot as plt

    T = 20
    t = np.arange(T) / 50.0
    rng = np.random.default_rng(0)
    angles = {j: rng.normal(size=(T, 3)) * 20 for j in LOWER_LIMB_JOINTS}
    truth = {j: a + 1.0 for j, a in angles.items()}
    valid = np.ones(T, bool)
    valid[5] = False
    flagged = np.zeros(T, bool)
    flagged[[3, 4]] = True
    fig = plot_lower_limb_angles(None, t, angles, truth=truth, valid=valid, flagged=flagged)
    axes = np.asarray(fig.axes).reshape(3, 3)
    for r, joint in enumerate(("hip", "knee", "ankle")):
        for k in range(3):
            ax = axes[r, k]
            lines = _lines(ax)
            for side in ("left", "right"):
                np.testing.assert_array_equal(lines[side], angles[f"{side}_{joint}"][:, k])
                np.testing.assert_array_equal(lines[f"{side} truth"], truth[f"{side}_{joint}"][:, k])
            assert ax.get_ylabel() == "deg" and ANGLE_AXES[joint][k] in ax.get_title()
            assert {tx.get_text() for tx in ax.get_legend().get_texts()} >= {"left", "right"}
            assert len(ax.patches) == 1  # the untracked frame, shaded
    assert len(_lines(axes[0, 0])["flagged"]) == 2
    assert [ax.get_xlabel() for ax in axes[-1]] == ["time (s)"] * 3
    plt.close(fig)


def test_one_panel_per_joint_centre(tmp_path):
    import matplotlib.pyplot as plt

    T = 12
    t = np.arange(T) / 30.0
    jc = np.random.default_rng(1).uniform(-1, 1, (T, names.NUM_JOINTS, 3))
    fig = plot_joint_panels(None, t, jc)
    used = [ax for ax in fig.axes if ax.get_title()]
    assert [ax.get_title() for ax in used] == list(names.JOINTS)
    for j, ax in enumerate(used):
        lines = _lines(ax)
        for a, axis in enumerate("xyz"):
            np.testing.assert_array_equal(lines[axis], jc[:, j, a])
        assert ax.get_ylabel() == "m" and ax.get_legend() is not None
    plt.close(fig)
    assert plot_joint_panels(tmp_path / "p.png", t, jc).stat().st_size > 10_000
