"""The online identifier as a conductor of components (see :mod:`online_wiener.online.identifier`).

=====================  ==========================================================
module                 concept
=====================  ==========================================================
``options``            :class:`Options`, the defaults shared by CLI, replay, service
``lags``               lag buffers, the auxiliary model (34), block rows, the row builder
``sums``               information sums of LS (24) and IV (36), residual variance
``stage1``             the Stage I protocol: recursive LS/IV or the Kalman filter
``stage2``             Stage II sums and the solve of (48)
``refiner``            the exact-likelihood refinement on sufficient statistics
``estimate``           :class:`Estimate`, the immutable snapshot built from named views
``state``              the versioned state format and the reader of the first one
``identifier``         :class:`OnlineIdentifier`, the conductor
``delay_search``       :class:`~.delay_search.DelaySearch`, the input delay chosen online
=====================  ==========================================================
"""

from .estimate import Estimate
from .identifier import OnlineIdentifier
from .options import Options

__all__ = ["OnlineIdentifier", "Estimate", "Options"]
