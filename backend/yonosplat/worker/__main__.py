"""`python -m yonosplat.worker`: the worker without the rest of the command line
(the same as `yonosplat worker`, but it imports nothing else before saying hello)."""

import argparse
import sys

from yonosplat.commands.worker import add_arguments, run

parser = argparse.ArgumentParser(prog="python -m yonosplat.worker", description=__doc__.splitlines()[0])
add_arguments(parser)
sys.exit(run(parser.parse_args()))
