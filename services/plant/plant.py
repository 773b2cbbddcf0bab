#!/usr/bin/env python3
"""Entry point of a simulated plant: ``online-wiener plant`` with these arguments.

    services/plant/plant.py --system paper --rate 1000 --duration 30 --name line1

(The plant takes its settings from the command line; see ``online-wiener plant --help``.)
"""

import sys

from online_wiener.cli import main

if __name__ == "__main__":
    sys.exit(main(["plant", *sys.argv[1:]]))
