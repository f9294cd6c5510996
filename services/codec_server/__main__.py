"""python -m services.codec_server --swarm lab --listen tcp/127.0.0.1:7448"""

import sys

from services.codec_server.main import cli

sys.exit(cli())
