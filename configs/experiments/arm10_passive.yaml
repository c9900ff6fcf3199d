# Issue #26 point 3, a second arm: the planar arm with 10 joints limited to +-45 deg, link lengths in the
# geometric ratio 1.5 summing to 1 (confsm.envs.planar.geometric_links(10, 1.5)), the hand point observed
# with Gaussian noise of 0.02; its state box is the bounding box of 200,000 random postures' hand points.
# Evaluation as on the 7-joint arm (200 workspace targets from the rest posture, 25 commands).
# This file: the passive arm (the paper's models, U-space); the baselines are named arms on it.
name: arm10_passive
environment: planar
seed: 0
epochs: 20
steps_per_epoch: 100
iterations: 10000
dt: 1.0
planar:
  links: [0.33921585523481257, 0.22614390348987504, 0.15076260232658337, 0.10050840155105557,
          0.06700560103403705, 0.04467040068935804, 0.02978026712623869, 0.019853511417492458, 0.013235674278328308, 0.00882378285221887]
  joint_min: [-45.0, -45.0, -45.0, -45.0, -45.0, -45.0, -45.0, -45.0, -45.0, -45.0]
  joint_max: [45.0, 45.0, 45.0, 45.0, 45.0, 45.0, 45.0, 45.0, 45.0, 45.0]
  home: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
  base: [0.0, 0.0]
  observe: hand
  hand_noise: 0.02
tasks:
  reach:
    part: arm
    joints: [j0, j1, j2, j3, j4, j5, j6, j7, j8, j9]
    state:
      kind: marker
      cameras: [hand]
    state_low: [-0.2, -0.95]
    state_high: [1.05, 0.95]
    joint_low: [-45.0, -45.0, -45.0, -45.0, -45.0, -45.0, -45.0, -45.0, -45.0, -45.0]
    joint_high: [45.0, 45.0, 45.0, 45.0, 45.0, 45.0, 45.0, 45.0, 45.0, 45.0]
    confidence: {kind: map, grid: [8, 8], sigma_s: 0.02}
    exploration: {mode: passive}
    evaluation:
      kind: workspace  # the workspace targets are drawn by evaluation.seed: no held-out file to build
      every: 20
      tolerance: 0.05
      workspace_targets: 200
      workspace_steps: 25
      at_samples: [100, 300, 600, 1000, 2000]
