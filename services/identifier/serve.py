#!/usr/bin/env python3
"""Entry point of the identifier service of a deployment: ``online-wiener serve`` with these arguments.

    services/identifier/serve.py --config services/identifier/config.example.json5

The service itself is :mod:`online_wiener.service` (installed with the package).
"""

import sys

from online_wiener.cli import main

if __name__ == "__main__":
    sys.exit(main(["serve", *sys.argv[1:]]))
