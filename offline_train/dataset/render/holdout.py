"""Held-out subsets of the real recordings (sampler notes, room impulse responses).

One grammar for both, resolved to a sorted tuple of names (file names as they
appear in their folder) before any work starts, so every worker of a build and
its ``summary.json`` see the same set:

============================  =====================================================================
spec                          held out
============================  =====================================================================
``every-N`` (``default``)     per group, in its sort order, the items with index ``i % N == N // 2``
                              (``every-3``: the 2nd, 5th, 8th … note of each string; a group's
                              first item (the open-string note) is always kept)
``none``                      nothing
``SEED/FRACTION``             per group, a seeded random ``FRACTION`` (0 … 1) of the items, rounded,
                              keeping at least one item of every group
``a.flac,b.flac`` / ``@LIST``  exactly those names (comma-separated, or one per line in the file
                              LIST); each must exist
============================  =====================================================================
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np


class HoldoutError(ValueError):
    """A held-out specification that cannot be resolved."""


def resolve_holdout(spec: str, groups: Mapping[str, Sequence[str]], *, default_every: int) -> tuple[str, ...]:
    """The names held out by ``spec`` (see the module notes), sorted.

    ``groups``: group key → its item names in their natural order (e.g. string →
    note files by pitch; one group for rooms). ``default_every``: the ``N`` of
    ``default``.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise HoldoutError(f"a held-out specification must be a non-empty string, got {spec!r}")
    spec = spec.strip()
    names = [n for items in groups.values() for n in items]
    if spec == "none":
        return ()
    if spec == "default":
        spec = f"every-{default_every}"
    out: list[str] = []
    if spec.startswith("every-"):
        try:
            every = int(spec.removeprefix("every-"))
        except ValueError:
            every = 0
        if every < 2:
            raise HoldoutError(f"held-out {spec!r}: expected every-N with an integer N >= 2")
        for items in groups.values():
            out += [n for i, n in enumerate(items) if i % every == every // 2]
        return tuple(sorted(out))
    if "/" in spec and not spec.startswith("@") and "," not in spec:
        seed_s, _, frac_s = spec.partition("/")
        try:
            seed, frac = int(seed_s), float(frac_s)
        except ValueError as e:
            raise HoldoutError(f"held-out {spec!r}: expected SEED/FRACTION such as 7/0.3") from e
        if not 0.0 <= frac <= 1.0:
            raise HoldoutError(f"held-out {spec!r}: FRACTION must be in 0..1")
        for key, items in sorted(groups.items()):
            k = min(int(round(frac * len(items))), max(len(items) - 1, 0))
            rng = np.random.default_rng([seed, zlib.crc32(str(key).encode())])
            out += [items[i] for i in sorted(rng.permutation(len(items))[:k])]
        return tuple(sorted(out))
    if spec.startswith("@"):
        path = Path(spec[1:])
        try:
            listed = [ln.strip() for ln in path.read_text().splitlines()]
        except OSError as e:
            raise HoldoutError(f"held-out list {path}: cannot be read ({e})") from e
        listed = [n for n in listed if n and not n.startswith("#")]
    else:
        listed = [n.strip() for n in spec.split(",") if n.strip()]
    known = set(names)
    unknown = [n for n in listed if n not in known]
    if unknown:
        raise HoldoutError(f"held-out names not found: {unknown}; expected names such as {sorted(known)[:3]}")
    return tuple(sorted(set(listed)))
