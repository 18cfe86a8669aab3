"""`python -m calligrax.data check|sheet`: checks and contact sheets of demonstrations."""

import sys

from calligrax import cli
from calligrax.data import commands

cli.run_main(commands.main, sys.argv[1:])
