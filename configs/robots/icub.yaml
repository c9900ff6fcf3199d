# iCub upper body (icub-models iCubGazeboV2_5 + eyes), simulated in MuJoCo by sim_bridge.
# Tasks (paper, Table IV): fixation u = (eyes_version, eyes_tilt, eyes_vergence), s = marker in
# `left` and `right`; reaching u = (r_shoulder_yaw, r_shoulder_pitch, r_elbow).
# Boards as on the real head (3 boards x 2 channels); one bus for the whole robot here, so the
# arm and torso boards take the next addresses. Limits are the iCub's (deg).
name: icub
driver: sim_bridge.daemon:SimBridge
can:
  bus: {interface: local, channel: icub}
  parts:
    head:
      joints:
        - {name: neck_pitch, board: 1, channel: 0, ticks_per_deg: 11.375, min: -40.0, max: 22.0, home: -20.0}
        - {name: neck_roll, board: 1, channel: 1, ticks_per_deg: -11.375, min: -20.0, max: 20.0, home: 0.0}
        - {name: neck_yaw, board: 2, channel: 0, ticks_per_deg: 11.375, min: -50.0, max: 50.0, home: 0.0}
        - {name: eyes_tilt, board: 2, channel: 1, ticks_per_deg: 22.75, min: -35.0, max: 15.0, home: 0.0, ref_speed: 100.0}
        - {name: eyes_version, board: 3, channel: 0, ticks_per_deg: 22.75, min: -50.0, max: 50.0, home: 0.0, ref_speed: 100.0}
        - {name: eyes_vergence, board: 3, channel: 1, ticks_per_deg: -22.75, min: 0.0, max: 50.0, home: 5.0, ref_speed: 100.0}
      # Each eye's pan stops at +-50 deg (sim_bridge/models/icub.py EYE_RANGES): left = version + vergence / 2,
      # right = version - vergence / 2. The cards' boxes do not know it; the learner's step keeps it (clipped).
      coupled_limits:
        - {weights: {eyes_version: 1.0, eyes_vergence: 0.5}, min: -50.0, max: 50.0}
        - {weights: {eyes_version: 1.0, eyes_vergence: -0.5}, min: -50.0, max: 50.0}
    right_arm:
      joints:
        - {name: r_shoulder_pitch, board: 4, channel: 0, ticks_per_deg: 11.375, min: -95.5, max: 10.0, home: -40.0}
        - {name: r_shoulder_roll, board: 4, channel: 1, ticks_per_deg: 11.375, min: 0.0, max: 160.8, home: 20.0}
        - {name: r_shoulder_yaw, board: 5, channel: 0, ticks_per_deg: 11.375, min: -37.0, max: 80.0, home: 10.0}
        - {name: r_elbow, board: 5, channel: 1, ticks_per_deg: 11.375, min: 15.0, max: 106.0, home: 70.0}
    torso:
      joints:
        - {name: torso_yaw, board: 6, channel: 0, ticks_per_deg: 45.5, min: -50.0, max: 50.0, home: 0.0, ref_speed: 20.0}
        - {name: torso_roll, board: 6, channel: 1, ticks_per_deg: 45.5, min: -30.0, max: 30.0, home: 0.0, ref_speed: 20.0}
        - {name: torso_pitch, board: 7, channel: 0, ticks_per_deg: -45.5, min: -20.0, max: 70.0, home: 0.0, ref_speed: 20.0}
cameras:
  left: {width: 320, height: 240, fx: 220.0, fy: 220.0, rate_hz: 30.0}
  right: {width: 320, height: 240, fx: 220.0, fy: 220.0, rate_hz: 30.0}
zenoh:
  listen: ["tcp/127.0.0.1:7448"]
sim:
  model: icub
  timestep: 0.001
  realtime_factor: 1.0
  # free: paced at realtime_factor, as hardware; lockstep: robot time advances only while the
  # learner waits (the same seed gives the same run); auto: free while no learner is attached, lockstep
  # while one is. Unset: lockstep embedded, auto for `confsm sim`, free for `python -m sim_bridge.daemon`.
  # sync: lockstep
  epoch: null  # robot time at start, s since 1970 (null: the wall time then)
  clock_period_ms: 10
  marker: {radius: 0.015, rgba: [0.1, 0.8, 0.1, 1.0]}
  cameras: {left: {mount: l_eye}, right: {mount: r_eye}}  # the eye each camera sits in
  model_options: {robot: iCubGazeboV2_5}  # the icub-models robot the model is built from
  # Joints no card drives: the left arm hangs a little away from the body; the right palm (and
  # its marker) turned toward the eyes.
  rest: {l_shoulder_roll: 15.0, l_elbow: 20.0, r_wrist_prosup: -50.0}
