"""python -m services.simulator --agents 3 --connect tcp/127.0.0.1:7447"""

import sys

from services.simulator.main import cli

sys.exit(cli())
