"""A task's options as one frozen dataclass (RecognitionOptions, PredictionOptions, TrajectoryOptions, beside each
task): every option's type, default, range and one-line meaning in one place, the way a model's keys live in its
class. conf/ composes them from here (`register_options`), `Options.parse` checks a config's values once, the task
reads `self.options.<key>`, and `surgformer.evaluate` may change the fields marked `test_time`."""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass

from surgformer.errors import ConfigError


def option(default, meaning: str, *, choices: tuple | None = None, lo: float | None = None,
           above: float | None = None, hi: float | None = None, below: float | None = None, inf: bool = False,
           test_time: bool = False):
    """A field: its default and meaning; `choices` for a string; for a number its range, each end closed (lo, hi)
    or open (above, below); `inf` where infinity is a meaningful value; `test_time`: a trained model may be
    re-tested with another value (surgformer.evaluate)."""
    return dataclasses.field(default=default, metadata={
        "meaning": meaning, "choices": choices, "lo": lo, "above": above, "hi": hi, "below": below, "inf": inf,
        "test_time": test_time})


@dataclass(frozen=True)
class Options:
    """Base of a task's options; a subclass names its task and lists its fields with `option(...)`."""

    TASK: typing.ClassVar[str] = ""

    @classmethod
    def fields(cls) -> dict[str, tuple[type, dict]]:
        """{name: (type, metadata)} in definition order."""
        hints = typing.get_type_hints(cls)
        return {f.name: (hints[f.name], f.metadata) for f in dataclasses.fields(cls)}

    @classmethod
    def test_time(cls) -> tuple[str, ...]:
        return tuple(k for k, (_, m) in cls.fields().items() if m["test_time"])

    @classmethod
    def parse(cls, values: dict | None, where: str = "task.options") -> Options:
        """The options from a config's values (missing keys at their defaults); ConfigError naming the first key
        that is not an option, or whose value has the wrong type, is out of range, NaN or an unwanted inf."""
        values = dict(values or {})
        known = cls.fields()
        for key in values:
            if key not in known:
                raise ConfigError(f"{where}.{key} is not an option of {cls.TASK} (its options: "
                                  f"{', '.join(known)}; {cls.__name__} in surgformer/tasks/)")
        for key, value in values.items():
            values[key] = check(f"{where}.{key}", value, *known[key])
        return cls(**values)

    def with_text(self, key: str, text: str) -> Options:
        """A copy with a test-time option set from its command-line text (`surgformer.evaluate key=text`)."""
        if key not in self.test_time():
            shown = f"only {', '.join(self.test_time())} change" if self.test_time() else "no option changes"
            raise ConfigError(f"{key} does not change at test time ({shown} for this task)")
        kind, meta = self.fields()[key]
        try:
            value = {bool: lambda s: {"true": True, "false": False}[s.lower()], int: int, float: float,
                     str: str}[kind](text)
        except (KeyError, ValueError):
            raise ConfigError(f"{key}={text!r} is not a {kind.__name__}") from None
        return dataclasses.replace(self, **{key: check(key, value, kind, meta)})

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def table(cls) -> str:
        """The options as a Markdown table (docs/tasks.md is generated from it: `make results`)."""
        rows = ["| `task.options.` | type | default | range or values | test time | what |", "|---" * 6 + "|"]
        for name, (kind, m) in cls.fields().items():
            default = getattr(cls(), name)
            values = " \\| ".join(m["choices"]) if m["choices"] else range_text(m) if kind in (int, float) else ""
            shown = str(default).lower() if isinstance(default, bool) else default
            rows.append(f"| `{name}` | {kind.__name__} | `{shown}` | {values} | {'yes' if m['test_time'] else ''} | "
                        f"{m['meaning'].replace('|', chr(92) + '|')} |")
        return "\n".join(rows)


def check(key: str, value, kind: type, meta: dict):
    """`value` as the field's type (an int where a float is wanted becomes a float), or a ConfigError."""
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {value!r}")
        return value
    if kind in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (kind is int and isinstance(value, float)):
            raise ConfigError(f"{key} must be a{' whole' if kind is int else ''} number, got {value!r}")
        if math.isnan(value) or (math.isinf(value) and not meta["inf"]):
            raise ConfigError(f"{key} must be a finite number, got {value!r}")
        if not in_range(value, meta):
            raise ConfigError(f"{key} must be in {range_text(meta)}, got {value!r}")
        return kind(value)
    if not isinstance(value, str):
        raise ConfigError(f"{key} must be a string, got {value!r}")
    if meta["choices"] and value not in meta["choices"]:
        raise ConfigError(f"{key} must be one of {', '.join(meta['choices'])}, got {value!r}")
    return value


def in_range(value: float, meta: dict) -> bool:
    lo, above, hi, below = meta["lo"], meta["above"], meta["hi"], meta["below"]
    return not ((lo is not None and value < lo) or (above is not None and value <= above) or
                (hi is not None and value > hi) or (below is not None and value >= below))


def range_text(meta: dict) -> str:
    """[0, 1), (0, inf), ...: the range as the error messages and the options table show it."""
    lo = f"[{meta['lo']:g}" if meta["lo"] is not None else f"({meta['above']:g}" if meta["above"] is not None \
        else "(-inf"
    hi = f"{meta['hi']:g}]" if meta["hi"] is not None else f"{meta['below']:g})" if meta["below"] is not None \
        else "inf" + ("]" if meta["inf"] else ")")
    return f"{lo}, {hi}"
