"""`python -m calligrax.demos`: expert demonstrations recorded to MCAP (`data.generate.main`)."""

import sys

from calligrax import cli
from calligrax.data import generate

if __name__ == "__main__":
    cli.run_main(generate.main, sys.argv[1:])
