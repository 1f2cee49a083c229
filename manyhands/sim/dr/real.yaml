# Domain randomization for training a policy for the real xArm6 + Allegro
# (`manyhands train ... --dr real`). Fields, units and sources:
# docs/sim2real/training.md; the dataclass is manyhands.sim.randomization.DomainRandomization.
# A [low, high] scale multiplies the nominal value by U(low, high), drawn per episode.
object_friction_scale: [0.5, 2.0]
object_density_scale: [0.5, 2.0]
object_size_scale: [0.9, 1.1]
finger_kp_scale: [0.5, 2.0]
finger_kd_scale: [0.5, 2.0]
joint_damping_scale: [0.5, 2.0]
joint_armature_scale: [0.5, 2.0]
object_pos_noise: 0.01      # m, std of the Gaussian on the observed object position
object_rot_noise: 0.05      # rad, std of the Gaussian rotation vector on its orientation
action_latency_steps: [0, 2]  # control steps (25 ms each in Relocate), an integer per episode
control_jitter: 0.1         # physics time per control step: period x U(0.9, 1.1)
fixed_object_pose: true     # observe the reset's (noisy) pose all episode: the real robot's one ICP estimate
