"""How steady this host's speed is: back-to-back fp32 matmul samples (`common.host_steadiness`)
for `--seconds`, printed as p10 / median / p90 and p90 / p10. Run it before trusting a figure
judged within a few percent (`make bench` prints it before and after its figures).

    .venv/bin/python benchmarks/host_steadiness.py [--seconds 30]
"""

from __future__ import annotations

import argparse
import sys

from common import cpu_header, host_steadiness, steadiness_line


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0)
    args = ap.parse_args(argv)
    if args.seconds <= 0:
        ap.error(f"--seconds must be positive, got {args.seconds:g}")
    print(cpu_header())
    print(steadiness_line(host_steadiness(args.seconds), f"over {args.seconds:g} s"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
