"""online-wiener: online identification of polynomial Wiener systems.

Two-stage instrumental variables (Janczak & Korbicz, 2019), batch and recursive,
with an exact-likelihood refinement.
"""

from .errors import OnlineWienerError
from .model import WienerModel, mse_index

__version__ = "0.1.0"

__all__ = ["OnlineWienerError", "WienerModel", "mse_index", "__version__"]
