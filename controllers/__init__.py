"""Pure, deterministic control: robot model, CasADi kinematics, IK, walking. No I/O."""
