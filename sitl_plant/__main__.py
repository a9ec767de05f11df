"""`python -m sitl_plant`: the same as `flatfield plant`."""
import argparse
import sys

from . import cli

parser = argparse.ArgumentParser(prog="python -m sitl_plant")
cli.add_arguments(parser)
sys.exit(cli.run(parser.parse_args()))
