"""`python -m calligrax.expert CHAR --out written.png`: the expert writes one character (`world.cell.main`)."""

import sys

from calligrax import cli
from calligrax.world import cell

if __name__ == "__main__":
    cli.run_main(cell.main, sys.argv[1:])
