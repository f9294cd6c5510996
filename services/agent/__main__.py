"""python -m services.agent --agent-id 0 --agents 3 --connect tcp/127.0.0.1:7447"""

import sys

from services.agent.main import cli

sys.exit(cli())
