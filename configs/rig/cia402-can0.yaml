# Template: YOUR coarse/fine dual stage on two CiA 402 servo drives (cyclic synchronous torque, mode 10)
# on SocketCAN can0. Copy this folder (the config and cia402-scaling.yaml) and edit every `# CHANGE:`.
# From a new bench to the first move: docs/real-drives.md. Schema: configs/README.md.
#   ip link set can0 type can bitrate 1000000 && ip link set can0 up
#   rmtc-hil check rig.yaml            # preflight (nodes, 0x1018, 0x6502, PDOs, 0x6076, heartbeats)
#   rmtc-hil identify rig.yaml --stage coarse --out plant.yaml   # then put its values in control:
#   rmtc-hil run rig.yaml              # and in another terminal: rmtc-hil ctl status / ctl move 0.01
# No emulator section: this is a real rig, the daemon talks to whatever answers on can0. The daemon
# writes the drives' RAM objects at every start and never stores them (0x1010); it does not home the
# drives: their zero is what 0x6064 reads (docs/real-drives.md, "Zero position and homing").
name: rig-cia402
drives:
  protocol: cia402
  interface: socketcan
  channel: can0                    # CHANGE: your SocketCAN interface (ip -details link show)
  bitrate: 1000000                 # CHANGE only together with `ip link ... bitrate` and every drive's setting
  scaling_file: cia402-scaling.yaml  # CHANGE: your scaling table (relative: beside this file)
  eds_file: null                   # null = drivers/cia402/rmtc_cst_drive.eds; its RPDO1/TPDO1 mapping is what
                                   # the daemon programs (docs/real-drives.md, "The EDS and the PDO mapping")
  axes:
    # CHANGE: node ids as set on the drives (1..127, unique, not master_node_id). software_limits_m:
    # written to 0x607D:1/2 (counts) in the drive's own frame, a backstop a little outside the
    # supervisor's limits below (null: 0x607D left as the drive has it)
    - {name: coarse, node_id: 1, software_limits_m: [-0.055, 0.055]}     # CHANGE: inside the travel
    - {name: fine, node_id: 2, software_limits_m: [-0.0006, 0.0006]}     # CHANGE: just beyond ±R
  heartbeat_period_s: 0.02         # the drives' heartbeat, written to 0x1017 (20 ms)
  heartbeat_timeout_s: 0.1         # the daemon declares a drive lost after 100 ms without one
  master_node_id: 127              # the daemon's own heartbeat, COB-ID 0x77F (no drive may use node 127)
  master_heartbeat_period_s: 0.02  # sent from the loop every 20 ms
  master_heartbeat_timeout_s: 0.1  # written to each drive's 0x1016:1: a drive whose master is silent this
                                   # long (daemon killed, host frozen) raises EMCY 0x8130 and reacts as its
                                   # 0x6007 / 0x1029 say. The time a dead daemon's last torque can act:
                                   # CHANGE: shorter is safer; raise it only if drives fault at start-up
  sdo_timeout_s: 0.5               # one SDO request at start-up
  configure_timeout_s: 5.0         # NMT + heartbeat waits per drive (a drive still booting)
  enable_timeout_s: 2.0            # CHANGE: longer if your drive releases a brake or phases its motor on enable
  sync_counter: false              # true: SYNC with a counter byte (only if your drive needs 0x1019)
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
  drive_timing: cia402-sync        # a synchronous RPDO acts at the next SYNC: one period of delay, 0.2 ms lag
  input_delay_samples: null        # CHANGE: 2 if your drive applies the RPDO one SYNC later still
  noise_std_m: 1.0e-6              # CHANGE: your encoders' position noise σ [m] (the design rule budgets it)
loop:
  period_s: 0.001                  # 1 kHz
  pacing: spin                     # sleep to 0.2 ms before the deadline, then busy-wait: the lowest jitter
  spin_margin_s: 0.0002
  frame_wait_s: 0.0005             # after SYNC, wait up to 0.5 ms for both TPDOs (returns when both are in);
                                   # the rest of the period is for the law and the RPDOs before the next SYNC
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
    min_position_m: -0.05          # CHANGE: the coarse travel the daemon allows, in the drive's frame, with room
    max_position_m: 0.05           # CHANGE: to stop before the hard stops; outside it, enabled = a trip
    u_max_v: 1.3                   # the supervisor's |u| clamp [V] (≥ control.gains.u_max_v)
    max_velocity_mps: 0.8          # CHANGE: overspeed trip, above what the stage reaches under control (b·u_max/a)
  fine:
    range_m: 0.0005                # ≤ control.fine.range_m
    range_action: clamp            # at ±R, a command pushing further out is zeroed (trip: a latched fault)
    u_max_v: 1.3                   # ≥ control.fine.gains.u_max_v
  following_error_m: 0.002         # CHANGE: |reference − end point| that trips; tighten once the rig is tuned
  missing_frames_hold: 5           # cycles a missing TPDO is held (last command repeated); one more trips
  frame_max_age_s: 0.002           # a TPDO older than this at the cycle counts as missing
  trip_on_error_passive: true      # a real bus should never go error passive: wiring or termination
telemetry:
  rrd: null                        # a recording of every run: rrd: rig.rrd, or `rmtc-hil run ... --rrd F`
