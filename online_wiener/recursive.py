"""The public home of the online identifier: :class:`OnlineIdentifier`, :class:`Estimate`, :class:`Options`.

The implementation lives in the subpackage :mod:`online_wiener.online` (one module per
component, see :mod:`online_wiener.online.identifier` for how the recursion works); this
module is the stable import path.

Examples
--------
>>> from online_wiener import OnlineIdentifier
>>> from online_wiener.systems import paper_system, generate
>>> d = generate(paper_system(), 3000, 0.01, seed=0)
>>> ident = OnlineIdentifier(2, 2, 5)
>>> est = ident.update_many(d.u, d.y)
>>> est.n, est.stage
(3000, 'ml')
>>> bool(abs(est.model.a[0] + 1.6253) < 0.01)
True
>>> OnlineIdentifier(2, 2, 5, refine=None).update_many(d.u, d.y).stage   # the paper's 2SIV
'iv'
"""

from __future__ import annotations

from .online.estimate import Estimate
from .online.identifier import OnlineIdentifier, Stage
from .online.options import Options

__all__ = ["OnlineIdentifier", "Estimate", "Options", "Stage"]
