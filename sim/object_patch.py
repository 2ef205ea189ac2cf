"""A missing object's light on the twin, carried from the hour that found it to the hours after.

The closed loop finds an object the scene lacks as a patch of counts on the twin (``validation.attribution``,
its three kinds: occluding, added, shaded). The site model carries it into later hours' twins, where the sun
and the sky have moved: the object is taken to be lit as the scene around it is, so its light is rescaled band
by band by how the twin's own mean signal over the object's box changed (a fixed reflectance under the same
illumination as its ground). A person who knows what the object is adds it to the scene instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ObjectPatch:
    """A missing object's light on the model, on its bounding box (``line0``, ``sample0`` its first line and
    sample): ``counts`` ``(lines, samples, bands)`` added to the model, and ``scene_counts`` ``(bands,)`` the
    model's mean signal above the bias over the box, what the object's light is carried relative to."""

    line0: int
    sample0: int
    counts: np.ndarray
    scene_counts: np.ndarray

    @property
    def box(self) -> tuple[slice, slice]:
        return (slice(self.line0, self.line0 + self.counts.shape[0]),
                slice(self.sample0, self.sample0 + self.counts.shape[1]))


def object_patch(patch: np.ndarray, region: np.ndarray, above: np.ndarray) -> ObjectPatch:
    """The bounding box of ``region`` cut from a full-size ``patch`` [counts]; ``above`` the model's counts
    above the bias, same shape."""
    ls, ss = np.nonzero(region)
    box = (slice(int(ls.min()), int(ls.max()) + 1), slice(int(ss.min()), int(ss.max()) + 1))
    return ObjectPatch(box[0].start, box[1].start, patch[box].astype(np.float32),
                       above[box].reshape(-1, above.shape[2]).mean(axis=0))


#: Below this mean signal [counts above bias] a band's ratio is not taken (a dark band's ratio is noise).
MIN_SCENE_COUNTS = 1.0


def relit(patch: ObjectPatch, above: np.ndarray) -> np.ndarray:
    """The patch's counts on a twin whose counts above the bias are ``above`` (full size): each band scaled
    by the box's mean signal now over its mean signal when found; a band too dark then keeps its counts."""
    now = above[patch.box].reshape(-1, above.shape[2]).mean(axis=0)
    then = np.asarray(patch.scene_counts, float)
    ratio = np.where(then > MIN_SCENE_COUNTS, now / np.maximum(then, MIN_SCENE_COUNTS), 1.0)
    return np.asarray(patch.counts, float) * np.clip(ratio, 0.0, None)
