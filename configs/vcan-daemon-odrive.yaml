# rmtc-hil run configs/vcan-daemon-odrive.yaml: the control daemon on SocketCAN vcan0 against two ODrive
# axes (CAN Simple node ids 0 coarse, 1 fine, torque control) in ANOTHER process, e.g.
#   rmtc-hil emulate configs/vcan-emulator-odrive.yaml   (lockstep, watchdog on)
#   rmtc-hil run configs/vcan-daemon-odrive.yaml --socket /tmp/rmtc.sock
#   rmtc-hil ctl move 0.05 --socket /tmp/rmtc.sock
# No emulator section: the daemon talks to whatever answers on the bus. The law and limits are
# configs/demo.yaml's (dual-stage RMTC with model feed-forward and NMC for the paper's stages).
# Schema: configs/README.md (sections of rmtc_hil/config/system.py); unknown keys are errors.
name: vcan-odrive
drives:
  protocol: odrive
  interface: socketcan
  channel: vcan0
  axes:
    - {name: coarse, node_id: 0}
    - {name: fine, node_id: 1}
  heartbeat_period_s: 0.05         # the axes' heartbeat rate (can.heartbeat_msg_rate_ms)
  heartbeat_timeout_s: 1.0         # the daemon declares a drive lost after this
  configure_timeout_s: 10.0
  enable_timeout_s: 5.0
control:
  kind: rmtc-ff
  nominal: {a: 10.0, b: 5.0}
  fine:
    nominal: {a: 10.0, b: 50.0}
    range_m: 0.0005
  nmc: {enabled: true}
  plan_coulomb_v: 0.0
  design: rule                     # gains from the design rule for the drives' real timing (the emulator's preset)
loop:
  period_s: 0.001
  pacing: sleep                    # no busy-wait: leaves the CPU to the emulator process on small machines
  # Against the LOCKSTEP emulator: the plant advances one period per command cycle, so the reference must too
  # (a slow machine that overruns then runs the whole loop slower than real time, but exactly as the
  # offline simulator does). Against the realtime emulator or real drives: reference_time: wall.
  reference_time: cycles
  frame_wait_s: 0.1                # wait up to 100 ms for the encoder estimates (returns when both are in):
                                   # the emulator process answers late on an emulated CPU
rt:
  enabled: false                   # vcan is a development bus; set true (and pacing: spin) for timing work
safety:
  coarse: {min_position_m: -0.2, max_position_m: 0.2, u_max_v: 1.3, max_velocity_mps: 0.8}  # b·u_max/a = 0.65 m/s
  fine: {range_m: 0.0005, u_max_v: 1.3}
  following_error_m: 0.005
  missing_frames_hold: 10
  frame_max_age_s: 0.002
