# James, 2-D visual reaching (paper section III-B, Table II/III): the main job, the best active variant
# measured on the rest-pose held-out set (docs/results.md, issue #16): active motor babbling with the
# least-confident-neighbour goal and the three confidence fixes measured on the prototype (SPEC.md), the
# same per-step compute and robot time as the paper's literal rule (james_literal.yaml). The arm7 options
# do not carry over: the HAL's transitions carry no postures (network.context, memory_start and
# episode_steps need them), and James' 2 joints determine the posture from the marker anyway.
# s = the green hand marker (x, y) in the eye camera; u = displacements of the upper-arm
# roll (r_shoulder_yaw) and the shoulder pitch (r_shoulder_pitch). Every value not set here
# is the paper's (Table III) or our documented choice (confsm/config.py).
name: james_active
environment: robot
robot: ../robots/james.yaml
# Embedded runs drive the simulator unpaced: the learner paces itself in robot time.
robot_overrides: ["sim.realtime_factor=max"]
seed: 0
epochs: 20
steps_per_epoch: 30
iterations: 10000
dt: 1.0
tasks:
  reach:
    part: right_arm
    joints: [r_shoulder_yaw, r_shoulder_pitch]
    state:
      kind: marker
      cameras: [eye]
    state_low: [0.0, 0.0]
    state_high: [320.0, 240.0]
    confidence: {kind: map, grid: [8, 8]}
    # s* = the least confident neighbouring cell; confidence scored only on U-space steps that were
    # not clipped at a joint limit; a goal cell given up after 2 clipped S-space steps toward it.
    exploration:
      mode: active
      goal: least_confident_neighbour
      score_only_u_space: true
      skip_clipped: true
      give_up_after_clipped: 2
    # Held-out reaching (issue #16): 16 targets far apart over the image, each reached from the rest pose
    # in 10 closed-loop S-space commands (a scripted servo needs at most 9: heldout/james_reach_rest.npz,
    # `confsm heldout`). The run reaches at epochs 0 and 20 itself, each evaluation 16 x (1 + 10) = 176
    # motions of robot time; at 5, 10 and 15 a twin of the robot beside it does (`beside`: another process,
    # from those epochs' checkpoints; the run's samples are as without it, issue #27).
    evaluation: {heldout: heldout/james_reach_rest.npz, start: rest, targets: 16, steps: 10, every: 20, beside: 5}
