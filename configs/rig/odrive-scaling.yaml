# Scaling table of YOUR two ODrive axes, read by configs/rig/odrive-can0.yaml (drives.scaling_file;
# a relative path there is read from that config's folder). Guide: docs/real-drives.md, "Scaling".
# Every number below is the shipped example's (drivers/odrive/scaling.yaml): a placeholder.
# ODrive reports position in motor turns and takes torque in N·m:
#   turns_per_m = gear_ratio / lead_m_per_rev;  Set_Input_Torque [N·m] = u [V] * torque_nm_per_v
# The N·m are only right if the ODrive's own torque constant is (motor torque_constant = 8.27 / KV).
family: odrive
axes:
  coarse:
    encoder_counts_per_rev: 16384    # CHANGE: your encoder's resolution (documents the position quantum)
    lead_m_per_rev: 0.010            # CHANGE: travel per screw revolution [m]
    gear_ratio: 1.0                  # CHANGE: motor revolutions per screw revolution
    torque_nm_per_v: 0.18            # CHANGE: N·m per volt of the law's u (your choice of unit; it scales b)
    rated_torque_nm: 0.6             # CHANGE: the motor's rated torque (informational for ODrive)
    max_torque_nm: 1.8               # CHANGE: the codec clamps Set_Input_Torque to this; keep the ODrive's
                                     # current limit >= max_torque_nm / torque_constant
  fine:
    encoder_counts_per_rev: 131072   # CHANGE
    lead_m_per_rev: 0.010            # CHANGE
    gear_ratio: 1.0                  # CHANGE
    torque_nm_per_v: 0.18            # CHANGE
    rated_torque_nm: 0.6             # CHANGE
    max_torque_nm: 1.8               # CHANGE
