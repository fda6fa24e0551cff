"""`python -m surgformer.data ROOT --task Knot_Tying`: what the reader used, repaired and skipped, and why.
ROOT `synthetic` summarises the embedded synthetic JIGSAWS (generated on first use)."""

import argparse
import sys

from surgformer.data.datamodule import load_data
from surgformer.data.jigsaws import DataError


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m surgformer.data", description=__doc__)
    p.add_argument("root", help="JIGSAWS root folder (holding <Task>/kinematics/...), or 'synthetic'")
    p.add_argument("--task", default="Suturing", help="Suturing, Knot_Tying, Needle_Passing, ...")
    p.add_argument("--cache-dir", default=None, help="parsed cache (default ~/.cache/surgformer)")
    p.add_argument("--no-cache", action="store_true")
    a = p.parse_args(argv)
    try:
        data = load_data(None if a.root == "synthetic" else a.root, a.task, a.cache_dir, not a.no_cache)
    except DataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(data.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
