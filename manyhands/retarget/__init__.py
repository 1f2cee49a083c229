"""Keypoint retargeting from the customized hand (or raw landmarks) to any registered robot hand.

Offline (the paper's translation step)::

    from manyhands.retarget import retarget_trajectory, source_from_customized
    result = retarget_trajectory(source_from_customized(customized_hand, qpos), "allegro")
    result.q            # (T, 6 + 16): root joints then finger joints, hand order
    result.joint_names, result.keypoint_error  # (T, K) metres

Online (live teleoperation from MediaPipe landmarks)::

    from manyhands.retarget import OnlineRetargeter
    retargeter = OnlineRetargeter("svh", mode="dexpilot")
    q_fingers = retargeter.retarget(landmarks)  # (21, 3) -> (20,), couplings applied

Layers, lowest first: ``clearance`` -> ``kinematics`` / ``tree`` -> ``problem``
(the per-frame objective and solver); ``keypoints`` (source keypoints), ``roots``
(root joints, arm IK), ``defaults`` -> ``config``; ``trajectory`` (offline) and
``online`` on top; ``episode_keypoints`` reads the source keypoints back from a
recorded episode.
"""

from manyhands.hand.palm import palm_point, wrist_frame
from manyhands.retarget.clearance import ObjectTrack, ObstacleGeom
from manyhands.retarget.config import MODES, RetargetConfig
from manyhands.retarget.keypoints import SourceKeypoints, source_from_customized
from manyhands.retarget.kinematics import HandKinematics
from manyhands.retarget.online import OnlineFrame, OnlineRetargeter
from manyhands.retarget.problem import FrameSolution, KeypointProblem
from manyhands.retarget.roots import ArmIK, flying_root_qpos
from manyhands.retarget.trajectory import RetargetResult, position_problem, retarget_trajectory

__all__ = [
    "MODES",
    "ArmIK",
    "FrameSolution",
    "HandKinematics",
    "KeypointProblem",
    "ObjectTrack",
    "ObstacleGeom",
    "OnlineFrame",
    "OnlineRetargeter",
    "RetargetConfig",
    "RetargetResult",
    "SourceKeypoints",
    "flying_root_qpos",
    "palm_point",
    "position_problem",
    "retarget_trajectory",
    "source_from_customized",
    "wrist_frame",
]
