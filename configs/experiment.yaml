# The paper's experimental dual-stage set-up (Section 5, Fig. 12): two BLDC ball-screw stages, the
# top one mimicking a fine actuator by a five times higher closed-loop bandwidth.
# Identified plant (docs/paper-notes.md: the unit of c is V/(m/s)):  H_i·ÿ + c_i·ẏ = u − C_fi
#   bottom (coarse): H1 = 0.2020 V/(m/s²), c1 = 2.25 V/(m/s), C_f1 = 0.11 V (+) / 0.13 V (−)
#   top (fine):      H2 = 0.1665 V/(m/s²), c2 = 1.35 V/(m/s), C_f2 = 0.09 V (+) / 0.29 V (−)
#   RPC/PO filter:   Q(z) = 0.1/(1 − 0.9 z⁻¹) on both stages
# What the paper does not give, and we chose (say so when you quote a result of this config):
#   - the coarse PD: the simulation's K_P = 90², K_D = 153 (closed-loop poles 56.3 and 712.3 rad/s);
#   - the fine PD: ω_n = 281.5 rad/s (5 × the coarse dominant pole 56.3 rad/s), ζ = 0.7:
#     K_P2 = ω_n²·H2 = 13192.8 V/m, K_D2 = 2ζω_n·H2 − c2 = 64.265 V/(m/s);
#   - the fine stage's compensator: the perturbation observer (19) (the core's fine stage has no
#     reference of its own for the RPC's feed-forward part);
#   - |u1| <= 1.3 V (the MTT uses |u| <= 1 V, as in the simulation), |u2| <= 5 V;
#   - R = 5 mm relative travel (the top stage is a long-travel stage; R only arms the clip (28)–(29));
#   - a 100 mm move, MTT (9)–(16) on the coarse model without friction, σ = 1 µm on both encoders;
#   - NMC off (as Fig. 14(a)); set nmc.enabled: true for Fig. 14(b).
name: experiment
description: "Section 5: the experimental dual-stage parameters (bottom = coarse, top = fine)"
kind: dual
controller: rmtc
seeds: 1
seed: 0
scenario:
  coarse: {h: 0.2020, c: 2.25, coulomb_pos_v: 0.11, coulomb_neg_v: 0.13}
  fine: {h: 0.1665, c: 1.35, coulomb_pos_v: 0.09, coulomb_neg_v: 0.29}
  coarse_nominal: {h: 0.2020, c: 2.25}
  fine_nominal: {h: 0.1665, c: 1.35}
  fine_range_m: 5.0e-3
  coupled: false
  distance_m: 0.1
  trajectory_coulomb: 0.0
  coarse_gains: {k_p: 8100.0, k_d: 153.0, u_max_v: 1.3, q_gain: 0.1, q_pole: 0.9, velocity_filter_w: 0.3,
                 error_rate: filtered-difference}
  fine_gains: {k_p: 13192.8, k_d: 64.265, u_max_v: 5.0, compensation: po, q_gain: 0.1, q_pole: 0.9,
               velocity_filter_w: 0.3}
  nmc: {enabled: false, k_p: 2000.0, k_d: 40.0}
  sensor: {noise_std_m: 1.0e-6}
  settings: {period_s: 0.001, settle_band_m: 1.0e-5, drive_timing: ideal}
