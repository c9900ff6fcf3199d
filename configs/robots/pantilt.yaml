# A pan-tilt camera head (the example of docs/adding-a-robot.md): two joints on one control card,
# one camera on the head, a green target in front of it. Simulated in MuJoCo by sim_bridge
# (sim_bridge/models/pantilt.py). Task (configs/experiments/pantilt_fixation.yaml): s = the target
# (x, y) in `eye`, u = displacements of pan and tilt.
name: pantilt
driver: sim_bridge.daemon:SimBridge
can:
  bus: {interface: virtual, channel: pantilt}
  parts:
    head:
      joints:
        # One board, two channels. Limits keep the target in view (+-30 deg pan moves it +-127 px,
        # +-20 deg tilt +-80 px at fx = 220 px); the head starts looking away from it.
        - {name: pan, board: 1, channel: 0, ticks_per_deg: 11.375, min: -30.0, max: 30.0, home: 15.0}
        - {name: tilt, board: 1, channel: 1, ticks_per_deg: 11.375, min: -20.0, max: 20.0, home: -10.0}
cameras:
  eye: {width: 320, height: 240, fx: 220.0, fy: 220.0, rate_hz: 30.0}
zenoh:
  listen: ["tcp/127.0.0.1:7449"]
sim:
  model: pantilt
  timestep: 0.001
  realtime_factor: 1.0
  # sync: lockstep  # unset: lockstep embedded, free as a daemon
  epoch: null
  clock_period_ms: 10
  marker: {radius: 0.03, rgba: [0.1, 0.8, 0.1, 1.0]}
  cameras:
    eye: {mount: head}  # on the tilting head, looking along it
  # The target, 1 m ahead at the height of the camera; `sway: 0.2` moves it 0.2 m left and right.
  model_options: {target: [1.0, 0.0, 0.33], sway: 0.0, sway_period: 4.0}
