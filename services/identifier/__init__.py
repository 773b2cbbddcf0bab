"""The online identifier service on Zenoh (``online-wiener serve``); see :mod:`services.identifier.service`."""

from .service import DEFAULT_ORDERS, IdentifierService, ServiceConfig, config_from_file, load_config_file, serve

__all__ = ["IdentifierService", "ServiceConfig", "config_from_file", "load_config_file", "serve", "DEFAULT_ORDERS"]
