"""The hand skeleton: MediaPipe's 21 landmarks, 15 articulated joints, 3 DoF per joint.

Conventions (right hand; a left hand is handled by mirroring y before fitting):

* Wrist frame: x points distally (wrist -> middle knuckle), y radially (towards
  the thumb), z dorsally (out of the back of the hand). A right hand lying palm
  down on a table therefore has its wrist frame aligned with the world.
* Every joint frame has its x axis along the bone it drives (towards the child).
* Each joint has three hinges applied in this order (intrinsic, as MuJoCo chains
  hinges inside one body): abduction about z, flexion about y, twist about x.
  Positive flexion curls the finger towards the palm (local -z).
"""

from __future__ import annotations

FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")

LANDMARK_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "little_mcp", "little_pip", "little_dip", "little_tip",
)
N_LANDMARKS = len(LANDMARK_NAMES)
WRIST = 0

# Landmarks of each finger from its base joint to its tip, thumb first.
FINGER_LANDMARKS: tuple[tuple[int, int, int, int], ...] = tuple(
    (1 + 4 * f, 2 + 4 * f, 3 + 4 * f, 4 + 4 * f) for f in range(5)
)
TIP_LANDMARKS: tuple[int, ...] = tuple(chain[-1] for chain in FINGER_LANDMARKS)
BASE_LANDMARKS: tuple[int, ...] = tuple(chain[0] for chain in FINGER_LANDMARKS)

# Parent of every landmark in the kinematic tree (-1 for the wrist).
LANDMARK_PARENT: tuple[int, ...] = (-1,) + tuple(
    WRIST if i % 4 == 1 else i - 1 for i in range(1, N_LANDMARKS)
)

# The 15 articulated joints, finger by finger, proximal to distal.
JOINT_NAMES: tuple[str, ...] = (
    "thumb_cmc", "thumb_mcp", "thumb_ip",
    "index_mcp", "index_pip", "index_dip",
    "middle_mcp", "middle_pip", "middle_dip",
    "ring_mcp", "ring_pip", "ring_dip",
    "little_mcp", "little_pip", "little_dip",
)
N_JOINTS = len(JOINT_NAMES)
JOINTS_PER_FINGER = 3
# Landmark at the centre of each joint, and the landmark each joint moves next.
JOINT_LANDMARK: tuple[int, ...] = tuple(
    FINGER_LANDMARKS[j // 3][j % 3] for j in range(N_JOINTS)
)
JOINT_CHILD_LANDMARK: tuple[int, ...] = tuple(
    FINGER_LANDMARKS[j // 3][j % 3 + 1] for j in range(N_JOINTS)
)
# Parent joint of every joint (-1: attached to the wrist frame).
JOINT_PARENT: tuple[int, ...] = tuple(-1 if j % 3 == 0 else j - 1 for j in range(N_JOINTS))

# The three rotational DoF of a joint, in the order they are applied.
DOF_NAMES: tuple[str, ...] = ("abd", "flex", "twist")
DOF_AXES: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (1.0, 0.0, 0.0))
N_DOF = N_JOINTS * len(DOF_NAMES)  # 45, as MANO / SMPL-X


def dof_name(joint: int, dof: int) -> str:
    """Name of one rotational DoF, e.g. ``index_pip_flex``."""
    return f"{JOINT_NAMES[joint]}_{DOF_NAMES[dof]}"
