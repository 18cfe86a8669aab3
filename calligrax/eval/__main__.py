"""`python -m calligrax.eval`: closed-loop evaluation (`eval.run.main`)."""

import sys

from calligrax import cli
from calligrax.eval import run

cli.run_main(run.main, sys.argv[1:])
