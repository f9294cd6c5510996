"""python -m services.codec_trainer --codec shred --connect tcp/127.0.0.1:7447"""

import sys

from services.codec_trainer.main import cli

sys.exit(cli())
