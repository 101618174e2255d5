"""The constraint methods: rows ``A u ≥ b`` of the safety-filter QP.

With ``a = ∂φ/∂x`` of the top function ``φ`` (``ψ_{m-1}`` unless shrunk), drift
``L_f φ``, ``a_D = a D`` and the GP mean ``μ``:

- ``hocbf`` (:class:`HOCBF`): ``a(f + g u) + α_m(φ) ≥ 0``
- ``gp-hocbf`` (:class:`GPHOCBF`): ``a(f + g u + Dμ) + α_m(φ) ≥ 0``
- ``gp-rhocbf`` (:class:`GPRHOCBF`): ``a(f + g u + Dμ) - ‖a_D‖ η̄ + α_m(φ) ≥ 0``
- ``issf-hocbf`` (:class:`ISSfHOCBF`): ``a(f + g u + Dμ) - ‖a_D‖²/ε + α_m(φ) ≥ 0``
- ``gp-p-hocbf`` (:class:`GPPHOCBF`): shrink ``ψ*_s = ψ_s - γ_{s+1}(ψ_s)``,
  ``γ_i = ε(ψ) η̄²/(4 k_i⋯k_m)``, chain on, then
  ``a(f + g u + Dμ) - ‖a_D‖²/ε(ψ_s) + k_m φ ≥ 0`` on ``φ = ψ*_{m-1}``.

Every row is scaled to unit ``‖A‖`` (when ``‖A‖ > 0``) and returned as
:class:`ConstraintRows`.
"""

from torchcbf.methods.base import ConstraintMethod
from torchcbf.methods.gp_p_hocbf import GPPHOCBF
from torchcbf.methods.hocbf import GPHOCBF, HOCBF
from torchcbf.methods.names import METHOD_NAMES, method_from_name
from torchcbf.methods.robust import GPRHOCBF, ISSfHOCBF
from torchcbf.rows import (
    ConstraintRows,
    RowChecks,
    RowDiagnostics,
    normalise_rows,
    normalise_rows_flagged,
)

__all__ = [
    "ConstraintMethod",
    "ConstraintRows",
    "RowChecks",
    "RowDiagnostics",
    "HOCBF",
    "GPHOCBF",
    "GPRHOCBF",
    "ISSfHOCBF",
    "GPPHOCBF",
    "METHOD_NAMES",
    "method_from_name",
    "normalise_rows",
    "normalise_rows_flagged",
]
