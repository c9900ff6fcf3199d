# James (IIT): fixed upper body, right arm, one fixed eye camera. Simulated in MuJoCo by
# sim_bridge (an approximation with iCub kinematics: see sim_bridge/models/james.py).
# The learner's task (paper, Table II): s = hand marker (x, y) in `eye`,
# u = (upper-arm roll r_shoulder_yaw, shoulder pitch r_shoulder_pitch).
name: james
driver: sim_bridge.daemon:SimBridge
can:
  bus: {interface: local, channel: james}
  parts:
    right_arm:
      joints:
        # Board 1: the two joints the paper's task moves. Their limits are the iCub's narrowed
        # to the eye's view (rest +-30 deg pitch, -37..+45 deg upper-arm roll) so the marker
        # stays in the image over the whole joint box.
        - {name: r_shoulder_pitch, board: 1, channel: 0, ticks_per_deg: 11.375, min: -60.0, max: 0.0, home: -30.0}
        - {name: r_shoulder_yaw, board: 1, channel: 1, ticks_per_deg: 11.375, min: -37.0, max: 45.0, home: 0.0}
        # Board 2: held at rest by its card (iCub limits; the roll encoder is mounted reversed).
        - {name: r_shoulder_roll, board: 2, channel: 0, ticks_per_deg: -11.375, min: 0.0, max: 160.8, home: 20.0}
        - {name: r_elbow, board: 2, channel: 1, ticks_per_deg: 11.375, min: 15.0, max: 106.0, home: 60.0}
cameras:
  eye: {width: 320, height: 240, fx: 220.0, fy: 220.0, rate_hz: 30.0}
zenoh:
  listen: ["tcp/127.0.0.1:7447"]
sim:
  model: james
  timestep: 0.001
  realtime_factor: 1.0
  # free: paced at realtime_factor, as hardware; lockstep: robot time advances only while the
  # learner waits (the same seed gives the same run); auto: free while no learner is attached, lockstep
  # while one is. Unset: lockstep embedded, auto for `confsm sim`, free for `python -m sim_bridge.daemon`.
  # sync: lockstep
  epoch: null  # robot time at start, s since 1970 (null: the wall time then)
  clock_period_ms: 10
  marker: {radius: 0.015, rgba: [0.1, 0.8, 0.1, 1.0]}
  # The eye camera, fixed in the head (torso frame, m): where it is and the point it looks at.
  cameras:
    eye: {mount: head, pos: [0.035, -0.06, 0.435], look_at: [0.33, -0.205, 0.015]}
