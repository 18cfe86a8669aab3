"""`python -m calligrax.write CHAR --out written.png`: the learned policy writes one character (`eval.write.main`)."""

import sys

from calligrax import cli
from calligrax.eval import write

if __name__ == "__main__":
    cli.run_main(write.main, sys.argv[1:])
