"""Settings of the cluttered procedural stream (docs/data.md §2.1) and the "clutter" test split.

A real scene cuts objects in more ways than two same-sized neighbours on a table do: other
surfaces stand between the camera and the object, the frame's border truncates it, a detector's
mask is wrong at its borders, the depth sensor mixes fore- and background at occlusion edges.
``Clutter`` holds one knob per such part; every default is off, so a ``ProceduralDataset`` without
it renders exactly the frames it rendered before the knobs existed. The training configs set them
under ``data.clutter`` (``configs/default.py:clutter`` turns them on).

The frame-level parts (distractors, truncation, flying pixels) are drawn from their own generator
``default_rng([seed, split_id, index, CLUTTER_TAG])``; the sample-level parts (imperfect masks,
training OccAug) are augmentations, drawn per epoch from ``default_rng([seed, split_id, index,
epoch, MASK_TAG])`` and applied only when the dataset augments (training).
"""

import dataclasses
import math
import numbers

CLUTTER_TAG = 9
MASK_TAG = 8


def _check(name, value, *, integer=False, low=None, high=None, high_open=False):
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (not integer or int(value) == value)
    ok = ok and (low is None or value >= low)
    ok = ok and (high is None or (value < high if high_open else value <= high))
    if not ok:
        kind = "an integer" if integer else "a number"
        span = " and ".join(
            t
            for t in (
                "" if low is None else f">= {low:g}",
                "" if high is None else f"{'<' if high_open else '<='} {high:g}",
            )
            if t
        )
        raise ValueError(f"{name} must be {kind} {span}, got {value!r}")


def _check_range(name, value, *, integer=False, low=0.0, high=None, high_open=False):
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise ValueError(f"{name} must be a pair (low, high), got {value!r}")
    for v in value:
        _check(name, v, integer=integer, low=low, high=high, high_open=high_open)
    if value[0] > value[1]:
        raise ValueError(f"{name} must have low <= high, got {tuple(value)!r}")


@dataclasses.dataclass(frozen=True)
class Clutter:
    """The knobs of the cluttered stream (all off by default: today's stream).

    Attributes:
      objects: (min, max) objects per training frame, or () for the dataset's own
        ``min_objects`` / ``max_objects`` (a knob here, not ``data.max_objects``, so that more
        objects in training leave the validation and test splits as they are).
      distractors: (min, max) occluders of no category per frame (boxes, cylinders, irregular
        blobs standing on the table in front of an object, a hand-like capsule reaching towards
        one), placed between the camera and a randomly chosen object; rendered into depth and
        colour, never into an instance mask.
      truncation: probability that a frame's camera is panned or tilted so that one object is cut
        by the image border.
      truncation_range: (low, high) fraction of that object's projected box width (or height)
        pushed outside the frame.
      mask_noise: probability that an instance's mask is made imperfect like a detector's
        (eroded or dilated border, a blob bleeding onto the neighbour or the table, holes).
      mask_noise_px: largest border error in pixels at 640 px image width (scaled with width).
      occaug_p: probability of an OccAug edge truncation of a training instance's mask.
      occaug_range: (low, high) fraction of the mask removed (drawn uniformly).
      flying_pixels: probability that a pixel at a depth discontinuity takes a depth between the
        fore- and the background (a mixed pixel) instead of its own.
    """

    objects: tuple = ()
    distractors: tuple = (0, 0)
    truncation: float = 0.0
    truncation_range: tuple = (0.1, 0.5)
    mask_noise: float = 0.0
    mask_noise_px: int = 3
    occaug_p: float = 0.0
    occaug_range: tuple = (0.1, 0.4)
    flying_pixels: float = 0.0

    def __post_init__(self):
        for name in ("objects", "distractors", "truncation_range", "occaug_range"):
            object.__setattr__(self, name, tuple(getattr(self, name)))  # lists from JSON
        if self.objects:
            _check_range("objects", self.objects, integer=True, low=1, high=16)
        _check_range("distractors", self.distractors, integer=True, high=16)
        for name in ("truncation", "mask_noise", "occaug_p", "flying_pixels"):
            _check(name, getattr(self, name), low=0.0, high=1.0)
        _check_range("truncation_range", self.truncation_range, high=0.9)
        _check("mask_noise_px", self.mask_noise_px, integer=True, low=1, high=32)
        _check_range("occaug_range", self.occaug_range, high=1.0, high_open=True)

    @property
    def is_off(self):
        return self == Clutter()

    @property
    def masks_on(self):
        """Whether the sample-level parts (imperfect masks, training OccAug) draw anything."""
        return self.mask_noise > 0 or self.occaug_p > 0

    @classmethod
    def from_mapping(cls, mapping):
        """A ``Clutter`` from a dict or ConfigDict of some of its fields (``data.clutter``).

        Raises:
          ValueError: for an unknown key, or a bad value (the message starts with the key).
        """
        mapping = dict(mapping or {})
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(mapping) - known)
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown clutter knob; known: {sorted(known)}")
        return cls(**mapping)


CLUTTER_DEFAULTS = dataclasses.asdict(Clutter())
"""The ``data.clutter`` section of ``base_config``: every knob off."""

CLUTTER_SPLIT = Clutter(objects=(3, 6), distractors=(1, 3), truncation=0.35, flying_pixels=0.3)
"""The "clutter" test split's fixed objects and occlusions. It keeps GT masks and no OccAug, like
the plain test split: it measures occlusion, not mask errors."""
