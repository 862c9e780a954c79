"""The robot model: its description (one TOML), kinematics, dynamics, the joint modules' friction."""
