# Template: YOUR coarse/fine dual stage on two ODrive axes (CAN Simple, firmware 0.6.x, torque
# control) on SocketCAN can0. Copy this folder (the config and odrive-scaling.yaml) and edit every
# `# CHANGE:`. From a new bench to the first move: docs/real-drives.md. Schema: configs/README.md.
#   ip link set can0 type can bitrate 1000000 && ip link set can0 up
#   rmtc-hil check rig.yaml            # preflight (heartbeats, axis errors, encoder rate, bus errors)
#   rmtc-hil identify rig.yaml --stage coarse --out plant.yaml   # then put its values in control:
#   rmtc-hil run rig.yaml              # and in another terminal: rmtc-hil ctl status / ctl move 0.01
# CAN Simple cannot configure an axis: set these with odrivetool on each ODrive (0.6.x names) and
# save_configuration() before it goes on the bus (docs/real-drives.md, "ODrive settings"):
#   odrv0.can.config.protocol = Protocol.SIMPLE; odrv0.can.config.baud_rate = 1000000
#   odrv0.axis0.config.can.node_id = 0               (the fine stage's axis: 1)
#   odrv0.axis0.config.can.encoder_msg_rate_ms = 1   (the 1 kHz feedback the loop reads)
#   odrv0.axis0.config.can.heartbeat_msg_rate_ms = 20  (= drives.heartbeat_period_s)
#   odrv0.axis0.config.enable_watchdog = True; odrv0.axis0.config.watchdog_timeout = 0.1  (seconds)
#   odrv0.axis0.controller.config.control_mode = ControlMode.TORQUE_CONTROL  (the daemon also sets it)
# Firmware 0.5.x (ODrive v3.6 boards) differs on the wire (heartbeat and error bits). The daemon speaks
# 0.6.x; once the drives section has a key for the firmware (planned: drives.odrive_firmware: "0.5"),
# set it here for a v3.6. Not yet a key: writing it today is an unknown-key error.
# No emulator section: this is a real rig. The daemon never writes the ODrive's configuration and does
# not home the axes: their zero is the ODrive's position estimate (docs/real-drives.md).
name: rig-odrive
drives:
  protocol: odrive
  interface: socketcan
  channel: can0                    # CHANGE: your SocketCAN interface (ip -details link show)
  bitrate: 1000000                 # CHANGE only together with `ip link ... bitrate` and can.config.baud_rate
  scaling_file: odrive-scaling.yaml  # CHANGE: your scaling table (relative: beside this file)
  axes:
    # CHANGE: the axes' can.node_id (0..63, unique on the bus; the two axes of one ODrive are two ids).
    # (software_limits_m is CiA 402 only: on an ODrive set its own limits with odrivetool)
    - {name: coarse, node_id: 0}
    - {name: fine, node_id: 1}
  heartbeat_period_s: 0.02         # CHANGE with heartbeat_msg_rate_ms: what the axes are set to send
                                   # (CAN Simple cannot write it; the daemon only checks timeout > period)
  heartbeat_timeout_s: 0.1         # the daemon declares an axis lost after 100 ms without a heartbeat
  configure_timeout_s: 5.0         # waiting for each axis's first clean heartbeat
  enable_timeout_s: 2.0            # CHANGE: how long an axis may take to reach CLOSED_LOOP_CONTROL
control:
  kind: rmtc-ff                    # coarse law: minimum-time trajectory + PD + RPC + model feed-forward
  nominal: {a: 10.0, b: 5.0}       # CHANGE: the coarse stage's nominal model, from `rmtc-hil identify`
                                   # (its `nominal:`; a = c/H [1/s], b = 1/H [m/s² per volt of u])
  gains: {u_max_v: 1.3}            # |u| the law saturates at [V]; ≤ safety.coarse.u_max_v. K_P/K_D/Q: design
  fine:
    nominal: {a: 10.0, b: 50.0}    # CHANGE: the fine stage's model, from `rmtc-hil identify --stage fine`
    range_m: 0.0005                # CHANGE: R, the fine stroke used is ±R around the fine stage's zero
    gains: {u_max_v: 1.3}          # ≤ safety.fine.u_max_v
  nmc: {enabled: true}             # null-motion control pulls the fine stage back to its zero
  u_plan_v: 1.0                    # |u| the minimum-time plans use: a margin below gains.u_max_v for feedback
  plan_coulomb_v: 0.0              # CHANGE: Coulomb friction [V] for the plans (identify's coulomb_pos/neg_v)
  design: rule                     # K_P, K_D, Q derived at start-up for the models, the timing and the noise
  drive_timing: odrive-async       # torque applied on reception, encoder estimates on the ODrive's own clock
                                   # (0–1 period old), current loop 1 ms (current_control_bandwidth 1000 rad/s)
  noise_std_m: 1.0e-6              # CHANGE: your encoders' position noise σ [m] (the design rule budgets it)
loop:
  period_s: 0.001                  # 1 kHz (the axes send encoder estimates every 1 ms on their own clock)
  pacing: spin                     # sleep to 0.2 ms before the deadline, then busy-wait: the lowest jitter
  spin_margin_s: 0.0002
  frame_wait_s: 0.0005             # wait up to 0.5 ms for a new estimate of each axis (returns when both are
                                   # in); the loop settles on the axes' phase, the rest is the law and the torques
  reference_time: wall             # real drives: the reference runs on the wall clock (cycles = lockstep emulators)
rt:
  enabled: true                    # needs CAP_SYS_NICE (SCHED_FIFO) and CAP_IPC_LOCK or a memlock limit (mlockall);
                                   # each step not permitted is a warning at start-up, never an error
  priority: 49                     # SCHED_FIFO, below PREEMPT_RT's IRQ threads (50) so the CAN IRQ is never starved
  cpu: null                        # CHANGE: the CPU to pin the loop to (null = the last one the process may use;
                                   # an isolcpus CPU must be in that set: start with `taskset -c ...`)
  lock_memory: true
safety:
  coarse:
    min_position_m: -0.05          # CHANGE: the coarse travel the daemon allows, in the ODrive's frame, with room
    max_position_m: 0.05           # CHANGE: to stop before the hard stops; outside it, enabled = a trip
    u_max_v: 1.3                   # the supervisor's |u| clamp [V] (≥ control.gains.u_max_v)
    max_velocity_mps: 0.8          # CHANGE: overspeed trip, above what the stage reaches under control (b·u_max/a)
  fine:
    range_m: 0.0005                # ≤ control.fine.range_m
    range_action: clamp            # at ±R, a command pushing further out is zeroed (trip: a latched fault)
    u_max_v: 1.3                   # ≥ control.fine.gains.u_max_v
  following_error_m: 0.002         # CHANGE: |reference − end point| that trips; tighten once the rig is tuned
  missing_frames_hold: 5           # cycles without a new estimate that are held (the drive clock drifts:
                                   # a period without a sample is normal now and then); one more trips
  frame_max_age_s: 0.002           # an estimate older than this at the cycle counts as missing
  trip_on_error_passive: true      # a real bus should never go error passive: wiring or termination
telemetry:
  rrd: null                        # a recording of every run: rrd: rig.rrd, or `rmtc-hil run ... --rrd F`
