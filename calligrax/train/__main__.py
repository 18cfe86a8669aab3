"""`python -m calligrax.train`: trains the policy (`train.run.main`)."""

import sys

from calligrax import cli
from calligrax.train import run

cli.run_main(run.main, sys.argv[1:])
