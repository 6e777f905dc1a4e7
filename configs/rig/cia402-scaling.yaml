# Scaling table of YOUR two CiA 402 drives, read by configs/rig/cia402-can0.yaml (drives.scaling_file;
# a relative path there is read from that config's folder). Guide: docs/real-drives.md, "Scaling".
# Every number below is the shipped example drive's (drivers/cia402/scaling.yaml): a placeholder.
#   counts_per_m  = encoder_counts_per_rev * gear_ratio / lead_m_per_rev   (0x6064 counts per metre)
#   target torque 0x6071 [per mille] = u [V] * torque_nm_per_v / rated_torque_nm * 1000
#   0x6072 max torque [per mille]    = max_torque_nm / rated_torque_nm * 1000  (written at start)
# Linear encoder / linear motor: lead_m_per_rev: 1.0, gear_ratio: 1.0, encoder_counts_per_rev = counts
# per metre (e.g. 20000000 for 50 nm), and the "torque" values are forces in N (0x6076 in mN).
family: cia402
axes:
  coarse:
    encoder_counts_per_rev: 131072   # CHANGE: increments per motor revolution (0x608F:1 / the drive's encoder)
    lead_m_per_rev: 0.010            # CHANGE: travel per screw revolution [m]
    gear_ratio: 1.0                  # CHANGE: motor revolutions per screw revolution
    torque_nm_per_v: 0.1911          # CHANGE: N·m per volt of the law's u (your choice of unit; it scales b)
    rated_torque_nm: 0.637           # CHANGE: MUST equal the drive's 0x6076 (mN·m / 1000); checked at start
    max_torque_nm: 1.911             # CHANGE: torque limit written to 0x6072; >= safety u_max_v * torque_nm_per_v
  fine:
    encoder_counts_per_rev: 1048576  # CHANGE
    lead_m_per_rev: 0.010            # CHANGE
    gear_ratio: 1.0                  # CHANGE
    torque_nm_per_v: 0.1911          # CHANGE
    rated_torque_nm: 0.637           # CHANGE: = the fine drive's 0x6076
    max_torque_nm: 1.911             # CHANGE
