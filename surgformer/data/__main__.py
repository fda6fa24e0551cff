"""`python -m surgformer.data ROOT --task Knot_Tying`: what the reader used, repaired and skipped, and why.
ROOT `synthetic` summarises the embedded synthetic JIGSAWS (generated on first use). With --table MAP.yaml (a
data.table mapping; `default`: conf/data/table.yaml's), ROOT is a folder of recordings in that layout.
--write-table DIR writes ROOT's trials as CSV recordings with label tables (the default column map, --hz
samples a second, timestamps jittered): `python -m surgformer.data synthetic --write-table demo` makes a
folder that `python train.py data=table data.root=demo` trains on; with --layout sensors, an open-surgery twin
of six hand sensors (conf/data/sensors.yaml reads it: `python train.py data=sensors data.root=demo`)."""

import argparse
import sys
from pathlib import Path

from surgformer.data.datamodule import load_data
from surgformer.data.schema import DataError
from surgformer.data.table_map import table_config
from surgformer.data.write import write_sensor_folds, write_sensors, write_table


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m surgformer.data", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", help="JIGSAWS root folder (holding <Task>/kinematics/...), or 'synthetic'")
    p.add_argument("--task", default="Suturing", help="Suturing, Knot_Tying, Needle_Passing, ...")
    p.add_argument("--cache-dir", default=None, help="parsed cache (default ~/.cache/surgformer)")
    p.add_argument("--no-cache", action="store_true")
    p.add_argument("--table", help="ROOT holds recordings read through this data.table map (YAML, or 'default')")
    p.add_argument("--write-table", metavar="DIR", help="write ROOT's trials as CSV recordings into DIR")
    p.add_argument("--hz", type=float, default=100.0, help="--write-table: samples a second")
    p.add_argument("--jitter", type=float, default=0.1, help="--write-table: timestamp jitter, in sample periods")
    p.add_argument("--layout", choices=("davinci", "sensors"), default="davinci",
                   help="--write-table: JIGSAWS's four manipulators (default), or six hand sensors with Euler angles, "
                        "frame-numbered labels and fold lists (conf/data/sensors.yaml)")
    a = p.parse_args(argv)
    try:
        table = table_config(a.table) if a.table else None
        data = load_data(None if a.root == "synthetic" else a.root, a.task, a.cache_dir, not a.no_cache,
                         source="table" if table else "jigsaws", table=table)
    except (DataError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.write_table:
        trials, out = data.trials + data.unlabelled, Path(a.write_table)
        if a.layout == "sensors":
            for i, trial in enumerate(trials):
                write_sensors(trial, out, "".join(data.users), seed=i)
            write_sensor_folds(out, "".join(data.users))
            print(f"{len(trials)} six-sensor recordings at 30 Hz in {out} (train on them: python train.py "
                  f"data=sensors data.root={out}; the dataset's folds: cv=files cv.dir={out / 'folds'})")
            return 0
        for i, trial in enumerate(trials):
            write_table(trial, out, hz=a.hz, jitter=a.jitter, seed=i)
        print(f"{len(trials)} recordings at {a.hz:g} Hz in {out} (train on "
              f"them: python train.py data=table data.root={out} data.task={a.task})")
        return 0
    print(data.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
