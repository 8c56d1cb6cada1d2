"""fusemap's stages: ingest photos and sensor logs, calibrate, SfM, build the graph, fuse,
export."""

import logging

# a library only adds a NullHandler; logging is configured in cli/ alone
logging.getLogger(__name__).addHandler(logging.NullHandler())
