# Beyond the paper (issue #16): the redundant-arm benchmark of the exploration literature on the numpy
# planar arm (confsm/envs/planar.py, observe: hand): 7 joints limited to +-60 deg, link lengths in the
# geometric ratio 3 summing to 1 (confsm.envs.planar.geometric_links(7)), the hand point observed with
# Gaussian noise of 0.02. Evaluation (confsm.evaluation.metrics.WorkspaceEvaluator): 200 targets uniform over the
# reachable workspace, reached from the rest posture (all joints 0) in 25 steps, at 100/300/600/1000/2000
# samples (K = 100 so that epochs end there). This file: the goal babbling baseline (nearest-neighbour
# model, confsm/core/baselines.py); arm7_passive.yaml is the passive arm.
name: arm7_goal_babbling
environment: planar
seed: 0
epochs: 20
steps_per_epoch: 100
iterations: 10000
dt: 1.0
planar:
  links: [0.666971637694419, 0.22232387923147298, 0.07410795974382434, 0.024702653247941443,
          0.008234217749313814, 0.0027447392497712718, 0.0009149130832570905]
  joint_min: [-60.0, -60.0, -60.0, -60.0, -60.0, -60.0, -60.0]
  joint_max: [60.0, 60.0, 60.0, 60.0, 60.0, 60.0, 60.0]
  home: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
  base: [0.0, 0.0]
  observe: hand
  hand_noise: 0.02
tasks:
  reach:
    part: arm
    joints: [j0, j1, j2, j3, j4, j5, j6]
    state:
      kind: marker
      cameras: [hand]
    state_low: [0.0, -1.0]
    state_high: [1.05, 1.0]
    joint_low: [-60.0, -60.0, -60.0, -60.0, -60.0, -60.0, -60.0]
    joint_high: [60.0, 60.0, 60.0, 60.0, 60.0, 60.0, 60.0]
    confidence: {kind: map, grid: [8, 8], sigma_s: 0.02}
    exploration: {mode: goal_babbling}
    evaluation:
      kind: workspace  # the workspace targets are drawn by evaluation.seed: no held-out file to build
      every: 20
      tolerance: 0.05
      workspace_targets: 200
      workspace_steps: 25
      at_samples: [100, 300, 600, 1000, 2000]
