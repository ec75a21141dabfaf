"""`python -m training`: the trainer's commands (train, export, eval, select)."""

import sys

from edge.cli import build_parser, run

from training.cli import register_train
from training.evaluate import register_eval
from training.export import register_export
from training.select import register_select

parser = build_parser([register_train, register_export, register_eval, register_select])
parser.prog = "python -m training"
sys.exit(run(parser))
