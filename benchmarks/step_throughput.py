"""Raw mj_step throughput of the hand + cube model versus env.step, as a ratio.

Run: python benchmarks/step_throughput.py [--domain cube_medium] [--steps 500]
(same as `grab-suite bench`).
"""

import sys

from grab_suite.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
