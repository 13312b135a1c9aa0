"""Robot descriptions shipped with wbc-dcm (installed as ``wbc_dcm.robots``): one folder per robot with a ``robot.toml``."""
