"""python -m services.router --listen tcp/127.0.0.1:7447"""

import sys

from services.router.main import cli

sys.exit(cli())
