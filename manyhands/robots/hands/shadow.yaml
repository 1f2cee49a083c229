# Shadow Dexterous Hand (E-series, right) from the gymnasium-robotics assets:
# the worked example of the add-a-hand path (manyhands.robots.custom_hand).
# Source model: gymnasium_robotics/envs/assets/hand/reach.xml (OpenAI's Shadow
# hand, MIT; meshes shipped with gymnasium-robotics). Names are the model's own.
name: shadow
description: Shadow Dexterous Hand, right, 22 finger joints (18 actuated), from gymnasium-robotics assets

model: package://gymnasium_robotics/envs/assets/hand/reach.xml
base_body: robot0:wrist            # drops the floor, targets, forearm and mount
palm_body: robot0:palm
palm_pos: [0.011, 0.0, 0.038]      # centre of the palm box robot0:C_palm0

frame:                             # in robot0:wrist, z runs to the fingers,
  distal: +z                       # the thumb (and index) lie at +x
  thumb: +x                        # and the palm faces -y
  wrist_pos: [0, 0, 0]             # the wrist joint WRJ1 sits at the body origin

# The 6-DoF flying root orients the wrist; the hand's own wrist becomes rigid.
remove_joints: [robot0:WRJ1, robot0:WRJ0]

fingers:                           # thumb first; joints proximal -> distal
  thumb: [robot0:THJ4, robot0:THJ3, robot0:THJ2, robot0:THJ1, robot0:THJ0]
  index: [robot0:FFJ3, robot0:FFJ2, robot0:FFJ1, robot0:FFJ0]
  middle: [robot0:MFJ3, robot0:MFJ2, robot0:MFJ1, robot0:MFJ0]
  ring: [robot0:RFJ3, robot0:RFJ2, robot0:RFJ1, robot0:RFJ0]
  little: [robot0:LFJ4, robot0:LFJ3, robot0:LFJ2, robot0:LFJ1, robot0:LFJ0]
dof_per_finger: [5, 4, 4, 4, 5]

# Palm + fingertips + middle phalanges. Tips are the model's sites; the mid
# keypoints are sites added at the origin of each medial link (the PIP joint,
# for the thumb the joint proximal to its medial link: thumb_mcp).
keypoints:
  - {body: robot0:thmiddle, landmark: thumb_mcp, name: th_mcp}
  - {site: robot0:S_thtip, landmark: thumb_tip}
  - {body: robot0:ffmiddle, landmark: index_pip, name: ff_pip}
  - {site: robot0:S_fftip, landmark: index_tip}
  - {body: robot0:mfmiddle, landmark: middle_pip, name: mf_pip}
  - {site: robot0:S_mftip, landmark: middle_tip}
  - {body: robot0:rfmiddle, landmark: ring_pip, name: rf_pip}
  - {site: robot0:S_rftip, landmark: ring_tip}
  - {body: robot0:lfmiddle, landmark: little_pip, name: lf_pip}
  - {site: robot0:S_lftip, landmark: little_tip}

# The distal joint J0 has no actuator: the fixed tendon robot0:T_FFJ1c
# (0.00705 q0 - 0.00805 q1 in [-0.001, 0.001]) ties it to J1, so the model
# already enforces q0 = 1.1418 q1 and no equality is added.
couplings:
  - {joint: robot0:FFJ0, master: robot0:FFJ1, multiplier: 1.1418, enforce: false}
  - {joint: robot0:MFJ0, master: robot0:MFJ1, multiplier: 1.1418, enforce: false}
  - {joint: robot0:RFJ0, master: robot0:RFJ1, multiplier: 1.1418, enforce: false}
  - {joint: robot0:LFJ0, master: robot0:LFJ1, multiplier: 1.1418, enforce: false}

# The model's own position actuators (kp 1 N m/rad, with force limits) are kept;
# these gains would only be used for finger joints it left unactuated.
actuators: {kp: 1.0, dampratio: 1.0}
armature: 0.001
root: {kp_linear: 2000.0, kp_angular: 100.0}
