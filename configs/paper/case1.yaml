# The paper's Section 4, case 1: no uncertainty (real plant = nominal model).
# rmtc-hil simulate configs/paper/case1.yaml [--controller ptos|ptos-continuous|rmtc|rmtc-ff] [--seeds 20]
name: case1
description: "Section 4, case 1: no uncertainty; plant ÿ + 10ẏ = 5u, D = 100 mm"
kind: single
controller: rmtc-ff       # rmtc = the paper's law; rmtc-ff = + model feed-forward (our extension)
seeds: 1                  # one run (seed 0) unless --seed/--seeds is given
seed: 0
scenario:
  plant: {a: 10.0, b: 5.0}                 # the REAL plant
  nominal: {a: 10.0, b: 5.0}               # the model the controller and the MTT are designed on
  distance_m: 0.1
  gains:                                   # the paper's RMTC parameters (Section 4, docs/paper-notes.md)
    k_p: 8100.0                            # K_P = 90² V/m
    k_d: 153.0                             # K_D = 2·0.85·√K_P V/(m/s)
    u_max_v: 1.3                           # marginal input |u| <= 1.3
    q_gain: 0.15                           # Q(z) = 0.15/(1 − 0.85 z⁻¹)
    q_pole: 0.85
    velocity_filter_w: 0.3                 # (39), w = 0.3
    error_rate: filtered-difference        # how ė is formed (the paper does not say)
  sensor: {noise_std_m: 1.0e-6}            # σ = 1 µm
  settings: {period_s: 0.001, settle_band_m: 1.0e-5, drive_timing: ideal}
