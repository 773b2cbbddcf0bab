"""online-wiener: online identification of polynomial Wiener systems.

Two-stage instrumental variables (Janczak & Korbicz, 2019), batch and recursive,
with an exact-likelihood refinement.
"""

__version__ = "0.1.0"

from .errors import OnlineWienerError  # noqa: E402
from .model import WienerModel, mse_index  # noqa: E402
from .recursive import Estimate, OnlineIdentifier  # noqa: E402

__all__ = ["OnlineWienerError", "WienerModel", "OnlineIdentifier", "Estimate", "mse_index", "__version__"]
