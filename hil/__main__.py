"""`python -m hil`: the HIL's own commands (the same as `coneracer sim` / `coneracer track`)."""

import sys

from edge.cli import build_parser, run
from hil.cli import register_hil, register_sim, register_slam, register_track

parser = build_parser([register_hil, register_sim, register_slam, register_track])
parser.prog = "python -m hil"
sys.exit(run(parser))
