"""The 1 kHz FR3 control stack: Pinocchio model, impedance law, torque QP, ruckig targets."""
