"""wbc-dcm: robust humanoid walking based on the divergent component of motion (DCM).

Modules, one idea each (controller side imports numpy, pinocchio/placo and proxsuite only):

- :mod:`wbc_dcm.lipm`         LIPM with finite feet, DCM, support polygons (paper eqs. 1-7, 20-22)
- :mod:`wbc_dcm.footsteps`    footstep sequence and step timing from gait parameters
- :mod:`wbc_dcm.dcm_planner`  DCM reference: backward recursion (eqs. 8-10) + Hermite DSP (eqs. 12-14)
- :mod:`wbc_dcm.config`       scenario files, ``--set`` overrides, validation

Conventions (used everywhere): SI units; world frame z up, x forward at start, y to the left; time
``t`` in seconds from the start of the scenario; 2-D ground quantities (DCM, CoP, footstep x-y) are
arrays of shape ``(2,)`` or ``(K, 2)``.
"""

__version__ = "0.1.0"

from .errors import ConfigError, PlanError, SolverError, StateError, WbcError  # noqa: F401
