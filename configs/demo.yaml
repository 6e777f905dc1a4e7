# rmtc-hil demo: the daemon and an emulated CiA 402 dual stage in one process, on python-can's
# in-process `virtual` bus, in lockstep (the plant advances one period per SYNC) with the timing of a
# real CiA 402 drive (`cia402-sync`: the RPDO applied at the next SYNC, a 0.2 ms current loop). A scripted
# sequence of point-to-point moves of the paper's dual stage (coarse (a, b) = (10, 5) with 0.1 V
# Coulomb friction, frictionless fine stage (10, 50), travel ±R = 0.5 mm, σ = 1 µm encoder noise).
# Schema: configs/README.md (sections of rmtc_hil/config/system.py); unknown keys are errors.
name: demo
drives:
  protocol: cia402
  interface: virtual
  channel: rmtc-demo
  axes:
    - {name: coarse, node_id: 1}
    - {name: fine, node_id: 2}
control:
  kind: rmtc-ff              # coarse law: MTT + PD + RPC + model feed-forward (our extension)
  nominal: {a: 10.0, b: 5.0}
  fine:
    nominal: {a: 10.0, b: 50.0}
    range_m: 0.0005
  nmc: {enabled: true}
  plan_coulomb_v: 0.0
  design: rule               # gains from the design rule for this plant, period and drive timing
  # drive_timing: null       # null = the drives' real preset (cia402-sync); the emulator's default too
loop:
  period_s: 0.001
  pacing: spin
  spin_sleep_s: 0.0002     # sleep 0.2 ms a cycle, busy-wait the rest: the cycle runs on a warm CPU (about 80 % of it)
safety:
  coarse: {min_position_m: -0.2, max_position_m: 0.2, u_max_v: 1.3, max_velocity_mps: 0.8}  # b·u_max/a = 0.65 m/s
  fine: {range_m: 0.0005, u_max_v: 1.3}
  following_error_m: 0.005
script:
  moves_m: [0.05, -0.03, 0.08, 0.0]
emulator:
  family: cia402
  clock: lockstep
  seed: 0
  stages:
    - name: coarse
      node_id: 1
      plant: {a: 10.0, b: 5.0, coulomb_pos_v: 0.1, coulomb_neg_v: 0.1}
      noise_std_m: 1.0e-6
    - name: fine
      node_id: 2
      plant: {a: 10.0, b: 50.0}
      noise_std_m: 1.0e-6
      travel_limits_m: [-0.0005, 0.0005]
  cia402: {master_node_id: 127, sdo_thread: false}   # SDO served inline by service(): no extra thread in the loop
