# The pan-tilt head (docs/adding-a-robot.md) learns to fixate its target, as the iCub's eyes do
# (paper section III-C) with one camera and two joints.
# s = the green target (x, y) in the head's camera (pixels); u = displacements of pan and tilt.
# s* is fixed at the image centre (`goal_state: center`: the camera's principal point); the state
# range is left out, so it is the camera's image box, [0, 0] to [320, 240] (configs/robots/pantilt.yaml).
name: pantilt_fixation
environment: robot
robot: ../robots/pantilt.yaml
# Embedded runs drive the simulator unpaced: the learner paces itself in robot time.
robot_overrides: ["sim.realtime_factor=max"]
seed: 0
epochs: 10
steps_per_epoch: 30
iterations: 2000
dt: 0.5
tasks:
  fixation:
    part: head
    joints: [pan, tilt]
    state:
      kind: marker
      cameras: [eye]
    # A head that lost the target for 5 steps looks from its start pose again.
    home_after_lost: 5
    # One global confidence decides U/S (as the iCub's fixation); the 8x8 map is kept for the figures.
    confidence: {kind: global, grid: [8, 8]}
    exploration: {mode: active, goal: fixed, goal_state: center}
