# The James experiment on the numpy planar arm (confsm/envs/planar.py): fast, for tests and
# development. Same task shape and parameters as james_active.yaml; shrink E, K, L with
# --set epochs=2 steps_per_epoch=10 iterations=200 for a quick run.
name: planar_active
environment: planar
seed: 0
epochs: 20
steps_per_epoch: 30
iterations: 10000
dt: 1.0
tasks:
  reach:
    part: arm
    joints: [upper_arm_roll, shoulder_pitch]
    state:
      kind: marker
      cameras: [eye]
    state_low: [0.0, 0.0]
    state_high: [320.0, 240.0]
    confidence: {kind: map, grid: [8, 8]}
    exploration: {mode: active, goal: most_confident_neighbour}
