"""The paper's model: robot, kinematics, linear-algebra forms, set-point filter, arbitration, gains, law."""
