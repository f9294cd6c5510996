"""python -m services.metrics --out runs/swarm --connect tcp/127.0.0.1:7447"""

import sys

from services.metrics.main import cli

sys.exit(cli())
