"""`python -m training`: the trainer's commands (train, export, eval, select)."""

import sys

from edge.cli import build_parser, run
from training.cli import register_eval, register_export, register_select, register_train

parser = build_parser([register_train, register_export, register_eval, register_select])
parser.prog = "python -m training"
sys.exit(run(parser))
