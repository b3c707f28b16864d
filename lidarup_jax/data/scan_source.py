"""The base of every random-access scan source: bounds checks and the skip-and-count policy.

A source is a random-access sequence (``len(src)``, ``src[i]``) of dicts of numpy arrays that a
``grain.MapDataset.source`` can wrap. `ScanSource` adds the ``on_error`` policy: with
``on_error="skip"`` a bad item is replaced by the next good index (``i+1, i+2, ...`` modulo the
length, so the substitution is deterministic and a resumed pipeline sees exactly the same
data), logged once, and counted in `SkipStats` (``source.skip_stats()``).
"""

from __future__ import annotations

import abc
import dataclasses
import logging
import operator
import threading
from typing import Any, Mapping, Optional

import numpy as np

from lidarup_jax.data.scans import MAX_LISTED, BadScanError, reason_of

__all__ = ["ON_ERROR", "SkipStats", "LockPickling", "ScanSource", "check_on_error"]

log = logging.getLogger("lidarup_jax.data")

ON_ERROR = ("raise", "skip")


def check_on_error(on_error: str, where: str) -> str:
    """`on_error` when it is "raise" or "skip", else ValueError naming `where`."""
    if on_error not in ON_ERROR:
        raise ValueError(f"{where}: on_error must be one of {ON_ERROR}, got {on_error!r}")
    return on_error


@dataclasses.dataclass(frozen=True)
class SkipStats:
    """What a source in ``on_error="skip"`` mode has skipped so far.

    Attributes:
      bad_items: distinct bad indices found when loading (each is logged once).
      substitutions: how many times a bad index was served by a substitute (grows
        every epoch that reaches a bad item; includes items read ahead by prefetch).
      skipped_at_listing: files dropped up front (e.g. truncated sizes) when listing.
      by_reason: counts of distinct bad items (listing included) per reason.
      examples: the first few error messages (file names included).
    """

    bad_items: int = 0
    substitutions: int = 0
    skipped_at_listing: int = 0
    by_reason: Mapping[str, int] = dataclasses.field(default_factory=dict)
    examples: tuple[str, ...] = ()

    @property
    def total_bad(self) -> int:
        """Distinct bad scans, found at listing or at load time."""
        return self.bad_items + self.skipped_at_listing

    def summary(self) -> str:
        reasons = ", ".join(f"{k}: {v}" for k, v in sorted(self.by_reason.items())) or "none"
        return (
            f"{self.total_bad} bad scan(s) skipped ({self.skipped_at_listing} at listing, "
            f"{self.bad_items} at load; {self.substitutions} substitution(s)); by reason: {reasons}"
        )


class LockPickling:
    """Pickling support for objects holding a `threading.Lock` in ``self._lock`` (grain may copy
    sources to worker processes): the lock is dropped and a fresh one made on unpickling."""

    def __getstate__(self):
        state = self.__dict__.copy()
        state.pop("_lock", None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()


class ScanSource(LockPickling, abc.ABC):
    """Base of the random-access sources: bounds checks and the ``on_error`` policy.

    Subclasses implement ``__len__``, ``load(index)`` (raising on bad data) and
    ``describe(index)`` (the file named in messages).

    Args:
      on_error: "raise" (default: the first bad item raises `BadScanError`) or "skip"
        (substitute the next good index, log once, count; see `skip_stats`).
      max_bad_fraction: in "skip" mode, raise once more than this fraction of the distinct
        items loaded so far were bad (checked after `min_items_for_fraction` items) —
        a systematic problem (wrong format, wrong directory) surfaces early instead of
        training on substitutes.
    """

    def __init__(self, *, on_error: str = "raise", max_bad_fraction: float = 0.5, min_items_for_fraction: int = 50):
        where = type(self).__name__
        check_on_error(on_error, where)
        if not 0.0 < max_bad_fraction <= 1.0:
            raise ValueError(f"{where}: max_bad_fraction must be in (0, 1], got {max_bad_fraction}")
        self.on_error = on_error
        self.max_bad_fraction = float(max_bad_fraction)
        self.min_items_for_fraction = int(min_items_for_fraction)
        self._lock = threading.Lock()
        self._bad: dict[int, str] = {}  # index -> reason
        self._good: set[int] = set()
        self._substitutions = 0
        self._listing_reasons: dict[str, int] = {}
        self._examples: list[str] = []

    # -- to implement
    @abc.abstractmethod
    def __len__(self) -> int: ...

    @abc.abstractmethod
    def load(self, index: int) -> dict[str, Any]:
        """Element `index` (0 <= index < len); raises `BadScanError` / OSError on bad data."""

    def describe(self, index: int) -> str:
        return f"{type(self).__name__}[{index}]"

    # -- policy
    def _record_listing_skip(self, err: BadScanError) -> None:
        self._listing_reasons[err.reason] = self._listing_reasons.get(err.reason, 0) + 1
        if len(self._examples) < MAX_LISTED:
            self._examples.append(str(err))
        log.warning("skipping bad scan at listing: %s", err)

    def _normalise_index(self, index) -> int:
        i = operator.index(index)
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"{type(self).__name__}: index {index} out of range for {n} items")
        return i

    def __getitem__(self, index) -> dict[str, Any]:
        i = self._normalise_index(index)
        if self.on_error == "raise":
            return self.load(i)
        n = len(self)
        for step in range(n):
            j = (i + step) % n
            with self._lock:
                known_bad = j in self._bad
            if known_bad:
                continue
            try:
                element = self.load(j)
            except (ValueError, OSError) as err:
                self._record_bad(j, err)
                continue
            with self._lock:
                self._good.add(j)
                if step:
                    self._substitutions += 1
            if step:
                element = dict(element)
                element["index"] = np.int64(j)
            return element
        raise BadScanError(self.describe(i), "empty", f"all {n} items of {type(self).__name__} are bad: {self.skip_stats().summary()}")

    def _record_bad(self, index: int, err: BaseException) -> None:
        reason = reason_of(err)
        with self._lock:
            if index in self._bad:
                return
            self._bad[index] = reason
            if len(self._examples) < MAX_LISTED:
                self._examples.append(str(err))
            nbad, ngood = len(self._bad), len(self._good)
        log.warning("skipping bad scan (%d skipped so far): %s", nbad, err)
        seen = nbad + ngood
        if seen >= self.min_items_for_fraction and nbad > self.max_bad_fraction * seen:
            raise BadScanError(
                self.describe(index),
                reason,
                f"{nbad} of the {seen} items read so far are bad (more than max_bad_fraction="
                f"{self.max_bad_fraction}); this looks systematic, e.g. the wrong format or directory. "
                f"First problems: {self._examples[:3]}",
            )

    def skip_stats(self) -> SkipStats:
        """Counts of what the skip mode has skipped so far (a consistent snapshot)."""
        with self._lock:
            by_reason = dict(self._listing_reasons)
            for r in self._bad.values():
                by_reason[r] = by_reason.get(r, 0) + 1
            return SkipStats(
                bad_items=len(self._bad),
                substitutions=self._substitutions,
                skipped_at_listing=sum(self._listing_reasons.values()),
                by_reason=by_reason,
                examples=tuple(self._examples),
            )

    def try_get(self, index) -> Optional[dict[str, Any]]:
        """The element at `index`, or None (counted and logged) if it is bad.

        Used by evaluation, which drops bad items instead of substituting them.
        With ``on_error="raise"`` this raises like ``src[index]``.
        """
        i = self._normalise_index(index)
        if self.on_error == "raise":
            return self.load(i)
        with self._lock:
            if i in self._bad:
                return None
        try:
            element = self.load(i)
        except (ValueError, OSError) as err:
            self._record_bad(i, err)
            return None
        with self._lock:
            self._good.add(i)
        return element
