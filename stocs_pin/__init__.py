"""stocs_pin: simultaneous trajectory optimisation and contact selection (STOCS).

Plans contact-rich manipulation (pushing, pivoting, rolling, sliding) on high-fidelity
geometry with Pinocchio (SE(3)), Coal (distances) and proxsuite (QP steps of the SQP).

Conventions: SI units, gravity -9.81 m/s^2 along world z, `pin.SE3` in the API and
quaternions in Pinocchio order (x, y, z, w) wherever a pose is stored as an array.
"""

__version__ = "0.1.0"
