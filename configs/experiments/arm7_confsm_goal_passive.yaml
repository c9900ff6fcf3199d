# Issue #26, ablation of arm7_confsm_goal.yaml: no S-space steps (exploration.s_space: false: every step is goal babbling's jump); everything else as there.
# Issue #26: the 7-joint redundant arm of the exploration literature on the numpy planar arm
# (confsm/envs/planar.py, observe: hand): 7 joints limited to +-60 deg, link lengths in the geometric ratio
# 3 summing to 1, the hand point observed with Gaussian noise of 0.02. Evaluation
# (confsm.evaluation.metrics.WorkspaceEvaluator): 200 targets uniform over the reachable workspace, each
# reached from the rest posture (all joints 0) in 25 commands, at 100/300/600/1000/2000 samples.
# This file: active goal babbling (confsm/core/goal_learner.py), the learner of issue #26:
# - goals uniform over the state range (exploration.interest: uniform; `progress`, explauto's
#   discretized_progress, is the ablation arm7_confsm_goal_lp.yaml: it measured worse);
# - each step S-space with probability C of the goal's cell (the paper's control confidence, eq. 11-12,
#   scored by the forward model's error on the posture reached, sigma 0.05 = 2.5 x the observation noise):
#   the forward model's inverse posture; else U-space: goal babbling's jump, the stored posture nearest the
#   goal plus 0.1 of each joint's range (exploration.sigma_explo_ratio);
# - the forward model: locally weighted linear regression of the hand point on the posture over the 20
#   nearest stored postures, the joints weighted by their learned influence (network.learn_weights);
# - reaching: one jump to the model's inverse, 24 closed-loop corrections of 0.3 of the observed error each,
#   ending at the posture whose observed hand point was nearest the target.
# Nothing in it is specific to this arm: arm10_confsm_goal.yaml is the same learner on another arm.
name: arm7_confsm_goal_passive
environment: planar
seed: 0
epochs: 20
steps_per_epoch: 100
iterations: 0  # nothing iterated: the forward model is re-indexed each epoch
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
    network: {neighbours: 20}
    confidence: {kind: map, grid: [8, 8], sigma_s: 0.02, control_error: prediction, sigma_outcome: 0.05}
    exploration: {mode: active_goal_babbling, interest: uniform, s_space: false}
    evaluation:
      kind: workspace  # the workspace targets are drawn by evaluation.seed: no held-out file to build
      every: 20
      tolerance: 0.05
      workspace_targets: 200
      workspace_steps: 25
      at_samples: [100, 300, 600, 1000, 2000]
