"""Long-running services of online-wiener on Eclipse Zenoh.

* :mod:`services.identifier` -- the online identifier service (``online-wiener serve``);
* :mod:`services.plant` -- a simulated plant publishing u/y samples (``online-wiener plant``).
"""
