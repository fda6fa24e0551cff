"""Channels, not slots: a recording is a set of named bodies (a manipulator, a tool, a hand sensor) of 19 columns
each (position 3, rotation 9 as a row-major matrix: continuous, velocity 3, angular velocity 3, gripper 1), then
one column per named scalar channel (force, distance, pedal). JIGSAWS is one layout of it: its four manipulators,
76 columns. `Inputs` is what a model reads of a layout (data.arm, data.features, data.bodies, data.track): the
feature columns in order and the positions the trajectory task predicts."""

from __future__ import annotations

from dataclasses import dataclass
from fnmatch import fnmatchcase
from functools import cached_property

import numpy as np

from surgformer.data.schema import FIELDS, PLAUSIBLE, DataError

BODY = 19  # columns of one body
DA_VINCI = ("mtm_left", "mtm_right", "psm_left", "psm_right")  # JIGSAWS's bodies, in its column order
COMPONENTS = ("x", "y", "z", *(f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)), "vx", "vy", "vz", "wx", "wy",
              "wz", "grip")
# data.features presets: group, every kind of the bodies read (the paper's 38 columns of one arm group) and every
# channel; dipietro, tooltip positions, linear velocities and gripper angles (DiPietro et al. 2016); both: group
# over every body. A list names kinds (pos, rot, vel, angvel, grip) and channels (by name, or `channels`: all).
PRESETS = {"group": ("pos", "rot", "vel", "angvel", "grip", "channels"), "dipietro": ("pos", "vel", "grip"),
           "both": ("pos", "rot", "vel", "angvel", "grip", "channels")}


@dataclass(frozen=True)
class Layout:
    """The columns of a kinematics array: BODY per body in `bodies`' order, then one per channel. `unmapped`:
    bodies whose columns are zeros (a table of da Vinci manipulators keeps JIGSAWS's 76 columns, recorded or not)."""
    bodies: tuple[str, ...] = DA_VINCI
    channels: tuple[str, ...] = ()
    unmapped: tuple[str, ...] = ()

    @property
    def width(self) -> int:
        return BODY * len(self.bodies) + len(self.channels)

    @property
    def da_vinci(self) -> bool:
        """Bodies named as JIGSAWS names them: data.arm picks its two manipulators."""
        return set(self.bodies) <= set(DA_VINCI)

    def column(self, body: str, field: str, i: int = 0) -> int:
        return BODY * self.bodies.index(body) + FIELDS[field][i]

    def name(self, c: int) -> str:
        """A column by name, e.g. 38 -> psm_left_x (JIGSAWS), 114 -> the first channel's name."""
        if c >= BODY * len(self.bodies):
            return self.channels[c - BODY * len(self.bodies)]
        return f"{self.bodies[c // BODY]}_{COMPONENTS[c % BODY]}"

    def limits(self) -> np.ndarray:
        """[width] the largest plausible magnitude of each column (PLAUSIBLE by field; channels: any finite)."""
        out = np.full(self.width, np.finfo(np.float32).max, dtype=np.float64)
        for b in range(len(self.bodies)):
            for f, cols in FIELDS.items():
                out[[BODY * b + c for c in cols]] = PLAUSIBLE[f]
        return out

    def as_dict(self) -> dict:
        return {"bodies": list(self.bodies), "channels": list(self.channels), "unmapped": list(self.unmapped)}


JIGSAWS = Layout()


@dataclass(frozen=True)
class Inputs:
    """What a model reads of `layout`: `bodies` (glob patterns, e.g. [left_*, right_*]; null: data.arm's two
    manipulators of a da Vinci layout, both of them with features=both, every body of any other layout), the
    `features` of each (a preset name or a list of kinds and channels), and the two bodies whose positions are
    `track`ed (the trajectory task's left and right tool; null: data.arm's tooltips, or the first two bodies
    read). Checked on creation: every problem named by its key."""
    layout: Layout = JIGSAWS
    arm: str = "mtm"
    features: str | tuple[str, ...] = "group"
    bodies: tuple[str, ...] | None = None
    track: tuple[str, ...] | None = None

    def __post_init__(self):
        for key in ("features", "bodies", "track"):
            v = getattr(self, key)
            if isinstance(v, (list, tuple)):
                object.__setattr__(self, key, tuple(str(x) for x in v))
            elif v is not None and (key != "features" or not isinstance(v, str)):
                raise DataError(f"data.{key} must be a list of names{' or a preset' if key == 'features' else ''}, "
                                f"got {v!r}")
        if self.arm not in ("mtm", "psm"):
            raise DataError(f"data.arm must be one of mtm, psm, got {self.arm!r}")
        self.kinds, self.position_columns  # noqa: B018 (every problem now, before any file is read)

    @cached_property
    def read_bodies(self) -> list[str]:
        lay = self.layout
        if self.bodies is not None:
            for p in self.bodies:
                if not any(fnmatchcase(b, p) for b in lay.bodies):
                    raise DataError(f"data.bodies: {p!r} matches no body of the recordings "
                                    f"({', '.join(lay.bodies)})")
            want = [b for b in lay.bodies if any(fnmatchcase(b, p) for p in self.bodies)]
        elif not lay.da_vinci:
            want = list(lay.bodies)
        else:
            want = list(DA_VINCI) if self.features == "both" else [f"{self.arm}_left", f"{self.arm}_right"]
        if missing := [b for b in want if b in lay.unmapped]:
            mapped = [b for b in lay.bodies if b not in lay.unmapped]
            raise DataError(f"data.arm={self.arm} (features={self.features}, bodies={self.bodies}) reads "
                            f"{', '.join(want)}, but data.table.columns maps {', '.join(mapped)} (no "
                            f"{', '.join(missing)})")
        return want

    @cached_property
    def kinds(self) -> list[tuple[int, str, int]]:
        """The columns read, in order: (column of the layout, field or 'channel', component)."""
        wanted = PRESETS.get(self.features) if isinstance(self.features, str) else self.features
        if wanted is None:
            raise DataError(f"data.features must be one of {', '.join(PRESETS)} or a list of kinds "
                            f"({', '.join(FIELDS)}) and channels, got {self.features!r}")
        lay, bad = self.layout, [k for k in wanted if k not in FIELDS and k != "channels"
                                 and k not in self.layout.channels]
        if bad:
            raise DataError(f"data.features: {bad[0]!r} is neither a kind ({', '.join(FIELDS)}) nor a channel of the "
                            f"recordings ({', '.join(lay.channels) or 'they have none'}; `channels`: all of them)")
        out = [(lay.column(b, f, i), f, i) for b in self.read_bodies for f in wanted if f in FIELDS
               for i in range(len(FIELDS[f]))]
        chans = [c for k in wanted for c in (lay.channels if k == "channels" else [k] if k in lay.channels else [])]
        out += [(BODY * len(lay.bodies) + lay.channels.index(c), "channel", 0) for c in dict.fromkeys(chans)]
        if not out:
            raise DataError(f"data.features={self.features!r} of data.bodies={self.bodies!r} reads no column")
        return out

    @property
    def columns(self) -> list[int]:
        return [c for c, _, _ in self.kinds]

    @property
    def width(self) -> int:
        return len(self.kinds)

    @cached_property
    def tracked(self) -> list[str]:
        lay = self.layout
        if self.track is not None:
            if len(self.track) != 2 or any(b not in lay.bodies or b in lay.unmapped for b in self.track):
                raise DataError(f"data.track must name two bodies of the recordings (the left and the right tool; "
                                f"bodies: {', '.join(lay.bodies)}), got {list(self.track)!r}")
            return list(self.track)
        if lay.da_vinci and {f"{self.arm}_left", f"{self.arm}_right"} <= set(lay.bodies):
            return [f"{self.arm}_left", f"{self.arm}_right"]
        bodies = self.read_bodies if len(self.read_bodies) >= 2 else list(lay.bodies)
        return (bodies * 2)[:2]  # one body in all: its position stands for both tools

    @cached_property
    def position_columns(self) -> list[int]:
        """xyz of the left, then the right tracked body: 6 columns of the layout."""
        return [self.layout.column(b, "pos", i) for b in self.tracked for i in range(3)]

    def names(self) -> list[str]:
        return [self.layout.name(c) for c in self.columns]

    def __str__(self) -> str:
        """What is read, in words: psm_left, psm_right: 38 features."""
        chans = [self.layout.name(c) for c, f, _ in self.kinds if f == "channel"]
        return f"{', '.join(self.read_bodies)}{''.join(' + ' + c for c in chans)}: {self.width} features"
