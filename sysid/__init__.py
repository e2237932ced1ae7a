"""sysid: the numerical core of the system-identification service.

A plain library on numpy arrays, usable from a notebook: no HTTP, no Redis, no files.
"""

from sysid import signals
from sysid.arx import ArxFit, ArxModel, FrequencyResponse, fit_diagnostics
from sysid.baselines_ls import cor_ls, ls_arx, msls
from sysid.delay import DelayEstimate, estimate_delay
from sysid.fmls import FmlsModel, fmls
from sysid.lad import LadSolution  # the function stays sysid.lad.lad: the name is the module's
from sysid.lp_check import LpCheckResult, LpRefit, lp_check
from sysid.modes import Mode, modes_from_poles
from sysid.order_sweep import OrderSweepResult, order_sweep
from sysid.subspace import SubspaceResult, closed_loop_subspace
from sysid.validation import ValidationResult, validate

__version__ = "0.1.0"

__all__ = [
    "ArxFit",
    "ArxModel",
    "DelayEstimate",
    "FmlsModel",
    "FrequencyResponse",
    "LadSolution",
    "LpCheckResult",
    "LpRefit",
    "Mode",
    "OrderSweepResult",
    "SubspaceResult",
    "ValidationResult",
    "__version__",
    "closed_loop_subspace",
    "cor_ls",
    "estimate_delay",
    "fit_diagnostics",
    "fmls",
    "lp_check",
    "ls_arx",
    "modes_from_poles",
    "msls",
    "order_sweep",
    "signals",
    "validate",
]
