# iCub, two concurrent learning processes (paper section III-C, Table IV), through the HAL like James.
# fixation: s = (xL, yL, xR, yR), the hand marker in the left and right eye images (pixels);
#           u = displacements of eyes_version, eyes_tilt, eyes_vergence (part head).
#           s* is fixed at the image centres. The paper writes (0, 0, 0, 0) for coordinates centred
#           on the image; our state is in raw pixels, so the goal is the principal points
#           ((width - 1) / 2, (height - 1) / 2) = (159.5, 119.5) of configs/robots/icub.yaml's cameras.
# reaching: s = (version, tilt, vergence) eye angles in degrees: the gaze, which is where the hand
#           is while fixation holds it at the image centres; u = displacements of the upper-arm roll
#           (r_shoulder_yaw), shoulder pitch (r_shoulder_pitch) and elbow (r_elbow) of right_arm;
#           s* uniform at random over the state range.
# The eyes step five times as often as the arm (interval 0.2 s against 1.0 s robot time), so in one
# epoch of K = 30 arm steps the eyes take 150. One global confidence per task decides U/S (the
# paper's "representative state confidence"); the maps are kept for the coverage metrics.
# Fixation is listed first: it settles the reaching state, and metrics.py evaluates it first.
name: icub_fixation_reaching
environment: robot
robot: ../robots/icub.yaml
# Embedded runs drive the simulator unpaced: the learner paces itself in robot time.
robot_overrides: ["sim.realtime_factor=max"]
seed: 0
epochs: 20
steps_per_epoch: 30
iterations: 10000
dt: 1.0
tasks:
  fixation:
    part: head
    joints: [eyes_version, eyes_tilt, eyes_vergence]
    state:
      kind: marker
      cameras: [left, right]
    state_low: [0.0, 0.0, 0.0, 0.0]
    state_high: [320.0, 240.0, 320.0, 240.0]
    interval: 0.2
    steps_per_epoch: 150
    # Eyes that lost the hand for 5 steps (1 s) look from their start pose again.
    home_after_lost: 5
    confidence: {kind: global, grid: [4, 4, 4, 4]}
    exploration: {mode: active, goal: fixed, goal_state: [159.5, 119.5, 159.5, 119.5]}
    # Held-out fixation trials: the hand placed by the arm, the eyes from a pose it was seen from; at its
    # epochs 0, 10 and 20 (`--set tasks.fixation.evaluation.every=5` for learning curves, as docs/results.md).
    evaluation: {every: 10}
  reaching:
    part: right_arm
    joints: [r_shoulder_yaw, r_shoulder_pitch, r_elbow]
    # The paper's order: "The learning process of the object fixation was run firstly, followed by
    # the learning of the arm reaching." Reaching learns in epochs 21-40 while fixation, learned,
    # keeps the hand at the image centres; in epochs 1-20 the arm holds still. (Babbling the arm
    # then, for varied hand poses, took the hand out of the eyes' reach: docs/results.md, set 2.)
    after: fixation
    waiting: hold
    state:
      kind: joints
      part: head
      joints: [eyes_version, eyes_tilt, eyes_vergence]
      # "The gaze when fixating the hand": the state counts only while fixation holds the hand within
      # 4 px of the centres (1 deg of gaze at fx = 220 px), waiting up to 2 s robot time for it. At
      # 10 px the gaze error (2.6 deg) was as large as an arm step's gaze change (about 4 deg).
      fixated_within: 4.0
      fixated_wait: 2.0
    # An arm whose hand stays out of sight (or unfixated) for 5 steps goes back to its start pose.
    home_after_lost: 5
    # The gaze range the hand was fixated at in the held-out babbling run (version -18..31, tilt
    # -35..15, vergence 12..50 deg), with a margin: uniform goals outside it are unreachable.
    state_low: [-25.0, -35.0, 5.0]
    state_high: [35.0, 15.0, 50.0]
    interval: 1.0
    steps_per_epoch: 30
    confidence: {kind: global, grid: [6, 6, 6]}
    exploration: {mode: active, goal: uniform}
    # A reaching trial step is one arm command and 5 fixation commands (an evaluation, 16 trials of 4 steps,
    # takes about as long as 3 epochs of learning): at its epochs 0, 10 and 20
    # (`--set tasks.reaching.evaluation.every=5` for learning curves).
    evaluation: {every: 10}
