"""`python -m training`: the trainer's commands (none yet: training lands with its own issue)."""

import sys

from edge.cli import build_parser, run

parser = build_parser([])
parser.prog = "python -m training"
sys.exit(run(parser))
