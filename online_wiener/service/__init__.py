"""The long-running parts of online-wiener on Eclipse Zenoh.

* :class:`IdentifierService` and :func:`serve` -- the online identifier service
  (``online-wiener serve``), configured by :class:`ServiceConfig`
  (:mod:`.config`); per-plant state in :mod:`.plant`, the recording in
  :mod:`.recording`, the queryables in :mod:`.queries`; :class:`StandbyService`
  (``serve --standby``, :mod:`.standby`) takes the plants over when the primary dies;
* :class:`PlantPublisher` -- a simulated plant publishing u/y samples
  (``online-wiener plant``, :mod:`.publisher`).

The runnable entry points, example configurations and a systemd unit of a
deployment are in the repository's ``services/`` folder.
"""

from .config import DEFAULT_ORDERS, ServiceConfig, config_from_file, load_config_file
from .identifier import IdentifierService
from .publisher import PlantPublisher, PlantStats
from .run import serve
from .standby import StandbyService

__all__ = ["IdentifierService", "StandbyService", "ServiceConfig", "config_from_file", "load_config_file", "serve", "DEFAULT_ORDERS",
           "PlantPublisher", "PlantStats"]
