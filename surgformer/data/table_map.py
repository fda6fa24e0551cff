"""The column map of data=table (`data.table`): which columns hold each body's position, rotation, velocities
and gripper (any bodies: JIGSAWS's four manipulators, a hand's sensors), the named scalar channels, the time
column and its unit, how users are read from file names, where labels are; checked field by field
(`TableSpec.from_config`) before any file is read."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from surgformer.data.channels import DA_VINCI, Layout
from surgformer.data.schema import GESTURE_NAMES, N_CLASSES, DataError

WIDTHS = {"pos": 3, "rot": 9, "quat": 4, "euler": 3, "vel": 3, "angvel": 3, "grip": 1}
UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
DERIVED = {"vel": "derived from the positions", "angvel": "derived from the rotations", "grip": "0",
           "rot": "the identity", "quat": "the identity", "euler": "the identity"}  # what a field left out becomes


@dataclass(frozen=True)
class TableSpec:
    """`data.table`: which files, which columns, and how users and labels are found. Checked on creation,
    every problem named by its key."""
    columns: dict  # body -> {field: column name or list of names}, in the layout's order; a body set to null is absent
    channels: dict | None = None  # a named scalar channel -> its column (force, distance, pedal)
    files: str = "*.csv"
    time: str = "time"
    time_unit: str = "s"
    user: str | None = None
    pattern: str = r"(?P<user>[A-Za-z]+)(?P<trial>\d+)$"
    labels: str | None = ".labels.csv"
    max_gap_s: float = 0.5
    hz: float | None = None  # recordings without a time column: sampled at this rate (row k at k / hz)
    gestures: list | str | None = None  # the label names in class order (class k + 1); auto: the label tables'
    # own, in natural order (G2 before G10); null: G1..G15
    background: str | None = None  # the label of no gesture (class 0, e.g. G0 or idle)
    label_frames: int | None = None  # label tables in frame numbers of this base (0 or 1) at hz; null: times
    label_end: str = "exclusive"  # a segment's end: exclusive | inclusive
    euler: str = "xyz"  # the `euler` columns' convention: the axes, lowercase extrinsic, uppercase intrinsic
    euler_unit: str = "deg"  # deg | rad

    @classmethod
    def from_config(cls, d: dict | None) -> TableSpec:
        d = dict(d or {})
        unknown = sorted(set(d) - set(cls.__dataclass_fields__))
        if unknown:
            raise DataError(f"data.table.{unknown[0]} is not a key of data.table "
                            f"(its keys: {', '.join(cls.__dataclass_fields__)})")
        cols = d.get("columns")
        if isinstance(cols, str):  # a preset's name: the whole map (a map given instead replaces it)
            if cols not in PRESETS:
                raise DataError(f"data.table.columns={cols!r} names no preset (presets: {', '.join(PRESETS)}); "
                                "or give the map: {psm_left: {pos: [x, y, z], ...}, ...}")
            cols = PRESETS[cols]()
        spec = cls(**{**d, "columns": _columns(cols), "channels": _channels(d.get("channels"))})
        if spec.time_unit not in UNITS:
            raise DataError(f"data.table.time_unit must be one of {', '.join(UNITS)}, got {spec.time_unit!r}")
        try:
            groups = re.compile(spec.pattern).groupindex
        except re.error as e:
            raise DataError(f"data.table.pattern {spec.pattern!r} is not a regular expression: {e}") from None
        if spec.user is None and "user" not in groups:
            raise DataError(f"data.table.pattern {spec.pattern!r} has no (?P<user>...) group and data.table.user "
                            "names no column: where does a recording's surgeon come from?")
        if spec.hz is not None and (isinstance(spec.hz, bool) or not isinstance(spec.hz, (int, float))
                                    or not 0 < spec.hz < 1e5):
            raise DataError(f"data.table.hz must be a sampling rate in Hz (or null: read data.table.time), got "
                            f"{spec.hz!r}")
        if spec.gestures not in (None, "auto") and (not isinstance(spec.gestures, (list, tuple)) or not 1 <= len(
                spec.gestures) < N_CLASSES or len(set(map(str, spec.gestures))) != len(spec.gestures)):
            raise DataError(f"data.table.gestures must list 1 to {N_CLASSES - 1} different label names (class 1, 2, "
                            f"...; the background label goes in data.table.background) or be auto, got "
                            f"{spec.gestures!r}")
        if spec.label_frames not in (None, 0, 1) or spec.label_end not in ("exclusive", "inclusive"):
            raise DataError("data.table.label_frames must be null (times), 0 or 1 (the first frame's number) and "
                            f"data.table.label_end exclusive or inclusive, got {spec.label_frames!r}, "
                            f"{spec.label_end!r}")
        if spec.label_frames is not None and not spec.hz:
            raise DataError("data.table.label_frames: frame-numbered label tables need the recordings' rate, "
                            "data.table.hz")
        e = str(spec.euler)
        if len(e) != 3 or not (set(e) <= set("xyz") or set(e) <= set("XYZ")) or e[0].lower() == e[1].lower() or \
                e[1].lower() == e[2].lower() or spec.euler_unit not in ("deg", "rad"):
            raise DataError("data.table.euler must name three axes, all lowercase (about the fixed axes) or all "
                            f"uppercase (the moving ones), no axis twice in a row (xyz, ZYX, zxz), and "
                            f"data.table.euler_unit deg or rad; got {spec.euler!r}, {spec.euler_unit!r}")
        if isinstance(spec.max_gap_s, bool) or not isinstance(spec.max_gap_s, (int, float)) or not spec.max_gap_s > 0:
            raise DataError(f"data.table.max_gap_s must be positive seconds, got {spec.max_gap_s!r}")
        return spec

    @property
    def needed(self) -> list[str]:
        """Every column read, the timestamp first (none with `hz`), the user column (where there is one) last."""
        names = ([] if self.hz else [self.time]) + [c for m in self.columns.values() for f in m.values() for c in f]
        names += list((self.channels or {}).values())
        return names + ([self.user] if self.user else [])

    def missing(self, path: str, header: list[str], line: str = "") -> DataError | None:
        """The error for a header that lacks a mapped column, naming the key that maps it."""
        absent = [c for c in self.needed if c not in header]
        if not absent:
            return None
        key = {self.time: "data.table.time", **({self.user: "data.table.user"} if self.user else {})}
        for m, fields in self.columns.items():
            for f, cs in fields.items():
                key.update({c: f"data.table.columns.{m}.{f}" for c in cs})
        key.update({c: f"data.table.channels.{n}" for n, c in (self.channels or {}).items()})
        c = absent[0]
        field = key[c].split(".")
        hint = "; set it to null if that channel is not recorded" if "channels" in key[c] else "" if (
            "columns" not in key[c]) else (
            f"; set {key[c]}=null if it is not recorded (then {DERIVED[field[4]]})" if field[4] in DERIVED else
            f"; set data.table.columns.{field[3]}=null if that body is not recorded")
        return DataError(f"{path}{line}: no column {c!r} ({key[c]} names it{hint}; {len(absent)} mapped column(s) "
                         f"absent; the file has {', '.join(header[:6])}{' ...' if len(header) > 6 else ''})")

    def class_of(self, label: str) -> int | None:
        """A label's class: 0 for the background, k + 1 for gestures[k] (or JIGSAWS's G<k>); None: unknown."""
        if self.background is not None and label == str(self.background):
            return 0
        if self.gestures:
            names = [str(g) for g in self.gestures]
            return names.index(label) + 1 if label in names else None
        return self.jigsaws_class(label)

    @staticmethod
    def jigsaws_class(label: str) -> int | None:
        g = label.upper().removeprefix("G")
        return int(g) if g.isdigit() and 1 <= int(g) < N_CLASSES else None

    def names(self) -> list[str]:
        """Each class's name as this dataset writes it (0: the background, or G0)."""
        base = [str(self.background) if self.background is not None else GESTURE_NAMES[0]]
        return base + ([str(g) for g in self.gestures] if self.gestures else list(GESTURE_NAMES[1:]))

    @property
    def layout(self) -> Layout:
        """The kinematics columns the recordings become: the mapped bodies in the map's order (da Vinci manipulators
        only: JIGSAWS's 76 columns, an unmapped one zero), then the channels."""
        channels = tuple(self.channels or {})
        if set(self.columns) <= set(DA_VINCI):
            return Layout(DA_VINCI, channels, tuple(b for b in DA_VINCI if b not in self.columns))
        return Layout(tuple(self.columns), channels)

    def as_dict(self) -> dict:
        """What a checkpoint records, so annotate and stream read new recordings as the model was trained."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _columns(cols) -> dict:
    if not isinstance(cols, dict) or not any(v for v in cols.values()):
        raise DataError("data.table.columns must map at least one body (a manipulator, a tool, a sensor: "
                        + ", ".join(DA_VINCI) + " or your own names) to its columns, e.g. psm_left: {pos: [x, y, "
                        "z], quat: [qx, qy, qz, qw], grip: jaw}")
    out = {}
    for m, fields in cols.items():
        if not isinstance(m, str) or not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", m):
            raise DataError(f"data.table.columns.{m}: a body's name is letters, digits and _ (e.g. left_index)")
        if not fields:
            continue  # null: this body is not recorded
        if not isinstance(fields, dict):
            raise DataError(f"data.table.columns.{m} must map fields ({', '.join(WIDTHS)}) to column names")
        got = {}
        for f, names in fields.items():
            if f not in WIDTHS:
                raise DataError(f"data.table.columns.{m}.{f}: not a field (expected {', '.join(WIDTHS)})")
            if names is None:
                continue
            names = [names] if isinstance(names, str) else list(names)
            if len(names) != WIDTHS[f] or not all(isinstance(n, str) for n in names):
                raise DataError(f"data.table.columns.{m}.{f} must name {WIDTHS[f]} column(s), got {names!r}")
            got[f] = names
        if "pos" not in got:
            raise DataError(f"data.table.columns.{m} must name its position columns (pos: [x, y, z])")
        if sum(f in got for f in ("rot", "quat", "euler")) > 1:
            raise DataError(f"data.table.columns.{m}: give one of rot (9 matrix entries), quat (x, y, z, w) or euler "
                            "(3 angles, data.table.euler's convention)")
        out[m] = got
    return out


def _channels(chans) -> dict | None:
    if chans is None:
        return None
    if not isinstance(chans, dict):
        raise DataError(f"data.table.channels must map a channel's name to its column (force: f_N), got {chans!r}")
    out = {}
    for n, c in chans.items():
        if not isinstance(n, str) or not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", n) or n == "channels":
            raise DataError(f"data.table.channels.{n}: a channel's name is letters, digits and _ (not 'channels')")
        if c is not None:
            if not isinstance(c, str):
                raise DataError(f"data.table.channels.{n} must name one column, got {c!r}")
            out[n] = c
    return out or None


def default_columns() -> dict:
    """The column map of the files `python -m surgformer.data --write-table` writes (preset `synthetic`)."""
    return {m: {"pos": [f"{m}_{a}" for a in "xyz"], "quat": [f"{m}_q{a}" for a in "xyzw"],
                "vel": [f"{m}_v{a}" for a in "xyz"], "angvel": [f"{m}_w{a}" for a in "xyz"], "grip": f"{m}_grip"}
            for m in DA_VINCI}


PRESETS = {"synthetic": default_columns}  # data.table.columns=<name>


def layout(table: str | None, modules=()) -> TableSpec | None:
    """The layout new recordings are read in: --table's map, else the one the (first) model was trained on (a map
    of gestures=auto takes the model's names: the classes its label tables gave it)."""
    found = [m.layout for m in modules if getattr(m, "layout", None)]
    if table:
        d = table_config(table)
        if d.get("gestures") == "auto" and found:
            d = {**d, "gestures": found[0]["gestures"]}
        return TableSpec.from_config(d)
    return TableSpec.from_config(found[0]) if found else None


def table_config(path: str) -> dict:
    """A data.table mapping from a YAML file (its keys, a data config holding `table:`, or a run's config.yaml);
    'default': the one in conf/data/table.yaml (what write_table writes)."""
    from omegaconf import OmegaConf

    from surgformer.files import CONF

    file = CONF / "data" / "table.yaml" if path == "default" else Path(path)
    if not file.is_file():
        raise DataError(f"--table {path}: no such YAML file (a data.table mapping, or 'default')")
    try:
        d = OmegaConf.to_container(OmegaConf.load(file), resolve=True)
    except Exception as e:  # OmegaConf's and YAML's own error kinds
        raise DataError(f"{file}: not a readable YAML mapping ({str(e).splitlines()[0][:100]})") from None
    if isinstance(d, dict) and isinstance(d.get("data"), dict):  # a run's config.yaml
        d = d["data"]
    d = d.get("table", d) if isinstance(d, dict) else d
    if not isinstance(d, dict):
        raise DataError(f"{file}: expected a data.table mapping (files, time, columns, ...)")
    TableSpec.from_config(d)  # every problem named now, before any file is read
    return d
