# The paper's dual stage (Sec. 4: coarse ÿ + 10ẏ = 5(u − f_c), f_c = ±0.1 V; fine ÿ + 10ẏ = 50u) written in
# the format `rmtc-hil identify --out` writes, to try `rmtc-hil tune plants/paper-dual --out DIR`
# without a rig. These are the paper's published values, not a measurement: the intervals, fits and
# sample counts are those of a clean 20 s identification at σ = 1 µm; yours come from `identify`.
coarse:
  plant: {a: 10.0, b: 5.0, coulomb_pos_v: 0.1, coulomb_neg_v: 0.1}
  nominal: {a: 10.0, b: 5.0}
  h: 0.2
  c: 2.0
  ci95: {h: 1.0e-05, c: 1.0e-04, coulomb_pos_v: 1.0e-05, coulomb_neg_v: 1.0e-05}
  fit_percent: 99.9
  fit_percent_velocity: 99.9
  samples_used: 18000
  duration_s: 20.0
  period_s: 0.001
  noise_std_m: 1.0e-06
  input_delay_s: 0.0
  warnings: []
fine:
  plant: {a: 10.0, b: 50.0, coulomb_pos_v: 0.0, coulomb_neg_v: 0.0}
  nominal: {a: 10.0, b: 50.0}
  h: 0.02
  c: 0.2
  ci95: {h: 1.0e-06, c: 1.0e-05, coulomb_pos_v: 1.0e-05, coulomb_neg_v: 1.0e-05}
  fit_percent: 99.9
  fit_percent_velocity: 99.9
  samples_used: 18000
  duration_s: 20.0
  period_s: 0.001
  noise_std_m: 1.0e-06
  input_delay_s: 0.0
  warnings: []
source: "the paper's published plant (not identified)"
