"""The shared model of the cell: robot geometry and kinematics, the joint grid,
obstacle models and the transform into joint space.  Imports no service and not sim/."""
