"""The articulated model's vocabulary: 15 segments, 14 joints and the kinematic tree.

Convention:
    Left and right are the subject's own. The root of the tree is the pelvis. Each joint
    connects a proximal (parent) segment to a distal (child) segment; the joint index of a
    segment is the joint that connects it to its parent.
"""
from __future__ import annotations

SEGMENTS: tuple[str, ...] = (
    "pelvis",
    "trunk",
    "head",
    "left_upper_arm",
    "left_forearm",
    "left_hand",
    "right_upper_arm",
    "right_forearm",
    "right_hand",
    "left_thigh",
    "left_shank",
    "left_foot",
    "right_thigh",
    "right_shank",
    "right_foot",
)
"""The 15 rigid segments, in index order (S = 15)."""

JOINTS: tuple[str, ...] = (
    "lumbar",
    "neck",
    "left_shoulder",
    "left_elbow",
    "left_wrist",
    "right_shoulder",
    "right_elbow",
    "right_wrist",
    "left_hip",
    "left_knee",
    "left_ankle",
    "right_hip",
    "right_knee",
    "right_ankle",
)
"""The 14 joints, in index order (J = 14)."""

JOINT_SEGMENTS: dict[str, tuple[str, str]] = {
    "lumbar": ("pelvis", "trunk"),
    "neck": ("trunk", "head"),
    "left_shoulder": ("trunk", "left_upper_arm"),
    "left_elbow": ("left_upper_arm", "left_forearm"),
    "left_wrist": ("left_forearm", "left_hand"),
    "right_shoulder": ("trunk", "right_upper_arm"),
    "right_elbow": ("right_upper_arm", "right_forearm"),
    "right_wrist": ("right_forearm", "right_hand"),
    "left_hip": ("pelvis", "left_thigh"),
    "left_knee": ("left_thigh", "left_shank"),
    "left_ankle": ("left_shank", "left_foot"),
    "right_hip": ("pelvis", "right_thigh"),
    "right_knee": ("right_thigh", "right_shank"),
    "right_ankle": ("right_shank", "right_foot"),
}
"""Joint name -> (proximal segment, distal segment)."""

NUM_SEGMENTS = len(SEGMENTS)
NUM_JOINTS = len(JOINTS)
SEGMENT_INDEX = {name: i for i, name in enumerate(SEGMENTS)}
JOINT_INDEX = {name: i for i, name in enumerate(JOINTS)}

# (J, 2) index pairs: JOINT_PAIRS[j] = (proximal segment index, distal segment index).
JOINT_PAIRS: tuple[tuple[int, int], ...] = tuple(
    (SEGMENT_INDEX[JOINT_SEGMENTS[j][0]], SEGMENT_INDEX[JOINT_SEGMENTS[j][1]]) for j in JOINTS
)

# SEGMENT_PARENT[s] = parent segment index, -1 for the root (pelvis).
SEGMENT_PARENT: tuple[int, ...] = tuple(
    -1 if s == 0 else next(p for (p, c) in JOINT_PAIRS if c == s) for s in range(NUM_SEGMENTS)
)
# SEGMENT_JOINT[s] = index of the joint connecting s to its parent, -1 for the root.
SEGMENT_JOINT: tuple[int, ...] = tuple(
    -1 if s == 0 else next(j for j, (p, c) in enumerate(JOINT_PAIRS) if c == s)
    for s in range(NUM_SEGMENTS)
)


def segment_depth() -> tuple[int, ...]:
    """Depth of each segment in the tree (pelvis = 0), shape (S,)."""
    depth = []
    for s in range(NUM_SEGMENTS):
        d, p = 0, SEGMENT_PARENT[s]
        while p >= 0:
            d, p = d + 1, SEGMENT_PARENT[p]
        depth.append(d)
    return tuple(depth)


SEGMENT_DEPTH = segment_depth()
