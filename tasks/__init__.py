"""Task-stack configurations shipped with wbc-dcm (installed as ``wbc_dcm.tasks``)."""
