"""The ranges of the numeric options, one table shared by the command line, the worker and
the Blender add-on (plain Python: the add-on reads it without numpy or torch).

Each `OptionRange` knows its API / worker key, its command-line flag and its add-on panel
field, so a value out of range gets the same check everywhere and a message in the words
of the place it came from ("--prune 2" on the command line, "Prune Below 2" in Blender).
"""

from __future__ import annotations

import argparse
import math
import re
from dataclasses import dataclass

from .errors import InputError


@dataclass(frozen=True)
class OptionRange:
    key: str  # the API / worker option name
    flag: str  # the command line's flag
    field: str | None  # the add-on's panel field, if it has one
    meaning: str  # what the value is, e.g. "an opacity"
    low: float
    high: float
    integer: bool = False
    high_open: bool = False  # the range is [low, high) instead of [low, high]

    @property
    def range_text(self) -> str:
        if self.integer:
            return f"a whole number from {self.low:g} to {self.high:g}"
        return f"a number in [{self.low:g}, {self.high:g}{')' if self.high_open else ']'}"

    def check(self, value, label: str | None = None):
        """``value`` as an int or float, or InputError saying ``label`` (default: the flag) and the range."""
        label = label or self.flag
        number = _number(value, self.integer)
        if number is None or not (self.low <= number and (number < self.high if self.high_open
                                                             else number <= self.high)):
            raise InputError(f"{label} {value!r}: give {self.meaning}, {self.range_text}")
        return number

    def argparse_type(self, text: str):
        """For ``add_argument(type=...)``: argparse reports the error with the flag."""
        try:
            return self.check(int(text) if self.integer else float(text))
        except (InputError, ValueError):
            raise argparse.ArgumentTypeError(f"{text!r}: give {self.meaning}, {self.range_text}") from None

    @property
    def blender_limits(self) -> tuple[float, float]:
        """(min, max) for a Blender property; an open upper end stays one step below it."""
        if self.high_open:
            return self.low, self.high - (1 if self.integer else 1e-6)
        return self.low, self.high


def _number(value, integer: bool):
    """``value`` as a finite int or float, else None; text is not a number (argparse converts it first)."""
    if isinstance(value, (bool, str, bytes)):
        return None
    try:
        number = float(value)
    except (TypeError, ValueError, OverflowError):
        return None
    if not math.isfinite(number):
        return None
    if integer:
        return int(number) if number == int(number) else None
    return number


RANGES: dict[str, OptionRange] = {option.key: option for option in (
    OptionRange("prune_threshold", "--prune", "Prune Below", "an opacity below which Gaussians are dropped",
                0.0, 1.0, high_open=True),
    OptionRange("views", "--views", "Views", "how many views to use", 1, 128, integer=True),
    OptionRange("refine_steps", "--refine", None, "a number of refinement steps (the paper: 200)", 0, 10_000,
                integer=True),
    OptionRange("preview_density", "--preview-density", "Preview Density", "the fraction of splats shown",
                0.001, 1.0),
    OptionRange("align_steps", "--align-steps", None, "a number of alignment steps", 0, 10_000, integer=True),
    OptionRange("post_opt_steps", "--post-opt-steps", None, "a number of post-optimisation steps", 0, 10_000,
                integer=True),
    OptionRange("align_lpips", "--align-lpips", None, "a loss weight", 0.0, 1000.0),
    OptionRange("limit", "--limit", None, "a number of scenes", 1, 10_000_000, integer=True),
)}

# Command-line flags that messages quote -> the add-on's name for the same setting.
ADDON_WORDS = {option.flag: option.field for option in RANGES.values() if option.field}
ADDON_WORDS.update({
    "--prune-threshold": "Prune Below",
    "--cameras": "the known cameras",
    "--checkpoint": "Checkpoint",
    "--device": "Device",
    "--dtype": "the precision",
    "--out": "the output path",
})
_FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")


def in_addon_words(message: str) -> str:
    """``message`` with the command-line flags it quotes named as the add-on's panel fields."""
    return _FLAG.sub(lambda match: ADDON_WORDS.get(match.group(0), match.group(0)), message)
