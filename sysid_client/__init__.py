"""Python client of the sysid service: ``Client`` (records, jobs, results, curves as numpy arrays) and
``ApiError``, the one exception it raises. The ``sysid`` command line is ``sysid_client.cli``."""

from sysid_client.client import Client, CurveArrays
from sysid_client.errors import ApiError

__all__ = ["ApiError", "Client", "CurveArrays"]
__version__ = "0.1.0"
